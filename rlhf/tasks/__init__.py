"""The embedded offline task(s): grammar-generated corpora, gold judges and the task's tokenizer.

Re-exports only; see :mod:`rlhf.tasks.grammar` and :mod:`rlhf.tasks.sentiment`.
"""

from rlhf.tasks.grammar import Grammar, rules_from_spec
from rlhf.tasks.sentiment import (
    build_tokenizer,
    gold_judge,
    gold_score,
    grammatical_fraction,
    is_grammatical,
    sample_corpus,
    sample_review,
    sample_sentence,
    sentiment_grammar,
    write_task,
)

__all__ = [
    "Grammar",
    "build_tokenizer",
    "gold_judge",
    "gold_score",
    "grammatical_fraction",
    "is_grammatical",
    "rules_from_spec",
    "sample_corpus",
    "sample_review",
    "sample_sentence",
    "sentiment_grammar",
    "write_task",
]
