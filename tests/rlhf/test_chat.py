"""Stop tokens of chat templates, and where a conversational example ends (rlhf.chat)."""

from __future__ import annotations

import pytest

from rlhf.chat import end_at_last_stop, end_of_turn_ids, stop_token_ids
from tests.rlhf.tiny_models import END_OF_TEXT, IM_END, TOKENIZERS, build_tokenizers


@pytest.fixture(scope="module")
def toks(tmp_path_factory):
    return build_tokenizers(tmp_path_factory.mktemp("chat"))


@pytest.mark.parametrize("variant", list(TOKENIZERS))
def test_stop_tokens_are_eos_and_the_templates_end_of_turn(toks, variant):
    tok = toks[variant]
    eot, eos = tok.convert_tokens_to_ids(IM_END), tok.eos_token_id
    assert end_of_turn_ids(tok) == [eot]
    assert stop_token_ids(tok) == ([eos] if eos == eot else [eos, eot])
    if TOKENIZERS[variant].eos == END_OF_TEXT:
        assert eos != eot  # the case that never stopped: EOS is not the end of turn


def test_the_sentiment_tokenizer_ends_turns_with_eos(tokenizer):
    assert stop_token_ids(tokenizer) == [tokenizer.eos_token_id]


def test_no_template_no_end_of_turn(toks):
    import copy

    tok = copy.deepcopy(toks["plain"])
    tok.chat_template = None
    assert end_of_turn_ids(tok) == [] and stop_token_ids(tok) == [tok.eos_token_id]


def test_end_at_last_stop_cuts_the_templates_trailing_text(toks):
    tok = toks["plain"]
    text = tok.apply_chat_template([{"role": "user", "content": "a"}, {"role": "assistant", "content": "b"}],
                                   tokenize=False)
    ids = list(tok(text, add_special_tokens=False)["input_ids"])
    eot = tok.convert_tokens_to_ids(IM_END)
    assert ids[-1] != eot  # ChatML writes a newline after <|im_end|>
    cut = end_at_last_stop(ids, tok)
    assert cut[-1] == eot and cut == ids[: len(cut)] and len(cut) == len(ids) - 1
    assert end_at_last_stop([5, 6, 7], tok) == [5, 6, 7]  # no stop token: unchanged
