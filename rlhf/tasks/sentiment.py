"""The embedded offline task: movie-review-like English from a weighted grammar, scored by VADER.

Why this task: every stage of the pipeline (base pretraining, SFT, reward modelling, DPO, PPO) must run on a
laptop CPU in minutes, offline. So the language is small (a few hundred words, one grammar), the gold judge is a
fixed lexicon scorer (VADER compound, no model download), and the grammar doubles as an exact test of fluency:
a policy that reward-hacks into "great great great ." is caught by :func:`is_grammatical`.

Pieces:

* A **review** is an opening (the prompt, e.g. "i thought the acting") followed by a completion that finishes
  the first sentence and may add one or two more ("was not very funny , but the soundtrack was great ."). The
  top rule ``REVIEW -> OPENING COMPLETION`` pairs opening and completion kinds, which keeps subject-verb
  agreement right across the prompt/completion boundary.
* **Everyday sentences** ("i went to the store in the morning .") make up about 30% of the pretraining corpus,
  so the base model learns English that is not a review and the review prompts are a real conditioning.
* Text is in a canonical spaced form: tokens separated by single spaces, with "," and "." as tokens.
  The word-level tokenizer's decode produces exactly this form.

Learnability is by design too. A review keeps one polarity across its clauses ("great and the acting was
wonderful", "great , but the acting was awful"), which a model can only do once it knows each word's polarity.
With mirror-image positive and negative branches nothing local separates "great" from "boring", and the demo's
tiny model trained for minutes put the same probability on either polarity after "great and" (measured on the
SFT model: 0.29 positive, 0.31 negative), so only about half of its samples were grammatical. Two changes give
polarity a local signal: intensifiers that go with one polarity ("remarkably good", "utterly boring", VADER
boosters with no valence of their own) and twelve-odd adjectives per polarity instead of 30-40, each seen more.

Sentiment balance is by design: positive and negative branches are weighted so that the mean VADER compound
of sampled completions is about 0 with most mass beyond +-0.3. A model fitted to the corpus is then near 0
on average, and RL towards the gold judge has room to move it up (or down).

Annotators who, like people, prefer fluent text (:func:`annotator_utility`, which ``rlhf preferences`` uses
when its config names it, as the demo's ``configs/sentiment/pipeline.yaml`` does): the simulated annotators
compare u = gold + fluency_weight * [grammatical] instead of gold alone. People rating reviews do not prefer
"great great great" to a sentence, but VADER does, so annotators who see only VADER label ungrammatical
piles of adjectives as better (on the demo's SFT pairs the grammatical response of a pair that differs in
grammaticality was preferred only 48% of the time) and the reward model, PPO and DPO learn to trade fluency for
gold. The annotators' P is still sigmoid((u(a) - u(b)) / tau), so the Bayes ceiling stays exact; the reported
gold metric stays VADER alone, and fluency is measured separately by :func:`is_grammatical`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import random
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from rlhf.tasks.grammar import Grammar, rules_from_spec

if TYPE_CHECKING:  # heavy imports load where they are used (DESIGN.md, convention 7)
    from transformers import PreTrainedTokenizerFast
    from vaderSentiment.vaderSentiment import SentimentIntensityAnalyzer

REVIEW = "REVIEW"
EVERYDAY = "EVERYDAY"
PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN = "<pad>", "<eos>", "<bos>", "<unk>"
# Order fixes the ids: <pad> is 0 so zero-filled buffers are padding; eos differs from pad so a model can
# learn to stop while padding stays masked out.
SPECIAL_TOKENS = (PAD_TOKEN, EOS_TOKEN, BOS_TOKEN, UNK_TOKEN)
ROLE_TOKENS = ("system", "user", "assistant", ":")
MODEL_MAX_LENGTH = 128
EVERYDAY_FRACTION = 0.3
CORPUS_TEST_FRACTION = 0.05
GOLD_JUDGE = "rlhf.tasks.sentiment:gold_judge"

# Renders "<bos> user : {content} <eos> assistant : {content} <eos>"; every piece is a whitespace-separated
# vocabulary token, so the word-level tokenizer encodes a rendered chat without <unk>.
CHAT_TEMPLATE = (
    "{{ bos_token }}"
    "{% for message in messages %}"
    "{% if message['role'] not in ['system', 'user', 'assistant'] %}"
    "{{ raise_exception('roles must be system, user or assistant') }}"
    "{% endif %}"
    " {{ message['role'] }} : {{ message['content'] }} {{ eos_token }}"
    "{% endfor %}"
    "{% if add_generation_prompt %} assistant :{% endif %}"
)

# The grammar. Nonterminals are UPPERCASE, terminals lowercase words or "," "." (a test checks this, which
# catches a misspelt nonterminal silently becoming a word). Weights are relative within a nonterminal.
# Sentiment words were picked from the VADER lexicon (their valence in comments where it matters); the
# _POS/_NEG split keeps each clause's polarity coherent, which gives completions strong, readable scores.
_SPEC: dict[str, list[str | tuple[str, float]]] = {
    # ------------------------------------------------------------------------------------- top level
    # Each alternative is (opening, completion): is_grammatical() relies on that two-symbol shape.
    REVIEW: [
        ("OPEN_PRED COMP_PRED", 4.0),
        ("OPEN_SUBJ_SG COMP_SUBJ_SG", 2.5),
        ("OPEN_SUBJ_PL COMP_SUBJ_PL", 1.0),
        ("OPEN_EXP COMP_EXP", 2.5),
    ],
    # --------------------------------------------------------------------------------------- openings
    # Openings stop right before the part that carries sentiment, and contain no negation, so the gold score
    # of the completion alone is the review's sentiment.
    "OPEN_PRED": [
        ("LEAD_OPT FILM COP_SG", 4.0),
        ("LEAD_OPT ASPECT_SG COP_SG", 3.0),
        ("LEAD_OPT ASPECT_PL COP_PL", 1.5),
        ("THINK FILM was", 2.0),
        ("THINK ASPECT_SG was", 2.0),
        ("THINK ASPECT_PL were", 1.0),
        ("WATCHERS watched WATCHED WHEN_OPT and it was", 2.0),
    ],
    "OPEN_SUBJ_SG": [("LEAD_OPT FILM", 2.0), ("LEAD_OPT ASPECT_SG", 3.0), "THINK FILM", ("THINK ASPECT_SG", 2.0)],
    "OPEN_SUBJ_PL": [("LEAD_OPT ASPECT_PL", 2.0), "THINK ASPECT_PL"],
    "OPEN_EXP": [
        ("LEAD , i", 2.0),
        ("i", 0.7),
        "WATCHERS_PL",
        "last night i",
        "last night we",
        "as a fan of the book , i",
        "at first i",
        "when it ended , i",
    ],
    "LEAD_OPT": [("", 5.0), "LEAD ,"],
    "LEAD": [
        "honestly",
        "overall",
        "to be honest",
        "in my opinion",
        "for me",
        "all in all",
        "in the end",
        "to be fair",
        "if you ask me",
        "i have to say",
        "as a whole",
    ],
    "THINK": [
        ("i thought", 3.0),
        "i felt that",
        "i think",
        "my friends and i thought",
        "we all agreed that",
        "everyone said that",
        "i have to say that",
    ],
    "WATCHERS": [("i", 2.0), "WATCHERS_PL"],
    "WATCHERS_PL": ["we", ("my friends and i", 2.0), "my wife and i", "my family and i", "my brother and i"],
    "WATCHED": [("it", 2.0), "this movie", "the film", "the new movie"],
    "WHEN_OPT": [("", 4.0), "last night", "yesterday", "last weekend", "on friday", "at the cinema", "on tv"],
    "FILM": [
        ("the movie", 3.0),
        ("the film", 2.0),
        ("this movie", 2.0),
        "this film",
        "the sequel",
        "the new movie",
        "the whole movie",
    ],
    "ASPECT_SG": [("ASPECT_SHORT", 12.0), "ASPECT_OF"],
    "ASPECT_SHORT": [
        ("the plot", 2.0),
        "the story",
        ("the acting", 2.0),
        "the soundtrack",
        "the music",
        "the director",
        "the script",
        "the dialogue",
        "the ending",
        "the cast",
        "the lead actor",
        "the lead actress",
        "the main character",
        "the cinematography",
        "the pacing",
        "the tone",
        "the final scene",
        "the narrator",
        "the first half",
        "the second half",
        "the camera work",
        "the editing",
        "the animation",
    ],
    "ASPECT_OF": ["the plot of this movie", "the ending of the film"],
    "ASPECT_PL": [
        "the twists",
        "the characters",
        "the actors",
        "the songs",
        "the visuals",
        "the visual effects",
        "the chase scenes",
        "the costumes",
        "the action scenes",
        "the side characters",
    ],
    "COP_SG": [("was", 3.0), "is"],
    "COP_PL": [("were", 3.0), "are"],
    # ------------------------------------------------------------------------------------ completions
    # A completion: a polar head, then either a same-polarity continuation or a contrast. Contrast with
    # "but" follows VADER's rule (clause after "but" weighs 1.5x, before it 0.5x), so it mostly flips the
    # score; "although" has no special rule, so it gives mixed, middling scores: both kinds add spread.
    "COMP_PRED": [
        ("PRED_POS REST_POS", 3.0),
        ("PRED_NEG REST_NEG", 3.8),
        ("PRED_POS CONTRA_TO_NEG", 1.2),
        ("PRED_NEG CONTRA_TO_POS", 1.0),
        ("PRED_NEU REST_NEU", 0.8),
    ],
    "COMP_SUBJ_SG": [
        ("VP_SG_POS REST_POS", 3.0),
        ("VP_SG_NEG REST_NEG", 3.8),
        ("VP_SG_POS CONTRA_TO_NEG", 1.2),
        ("VP_SG_NEG CONTRA_TO_POS", 1.0),
        ("VP_SG_NEU REST_NEU", 0.8),
    ],
    "COMP_SUBJ_PL": [
        ("VP_PL_POS REST_POS", 3.0),
        ("VP_PL_NEG REST_NEG", 3.8),
        ("VP_PL_POS CONTRA_TO_NEG", 1.2),
        ("VP_PL_NEG CONTRA_TO_POS", 1.0),
        ("VP_PL_NEU REST_NEU", 0.8),
    ],
    "COMP_EXP": [
        ("EXP_POS REST_POS", 3.0),
        ("EXP_NEG REST_NEG", 3.8),
        ("EXP_POS CONTRA_TO_NEG", 1.2),
        ("EXP_NEG CONTRA_TO_POS", 1.0),
        ("EXP_NEU REST_NEU", 0.8),
    ],
    # Verb phrases after a subject in the prompt ("i thought the acting" -> "was great").
    "VP_SG_POS": [("LINK_SG PRED_POS", 6.0), "made me laugh", "made me smile", "really worked for me"],
    "VP_SG_NEG": [("LINK_SG PRED_NEG", 6.0), "ruined it for me", "made no sense"],
    "VP_SG_NEU": [("LINK_SG PRED_NEU", 4.0), "was about what i expected", "reminded me of an old movie"],
    "VP_PL_POS": [("LINK_PL PRED_POS", 6.0), "made me laugh", "made me smile", "really worked for me"],
    "VP_PL_NEG": [("LINK_PL PRED_NEG", 6.0), "ruined it for me", "made no sense"],
    "VP_PL_NEU": [("LINK_PL PRED_NEU", 4.0), "were about what i expected"],
    "LINK_SG": [("was", 6.0), "felt", "seemed"],
    "LINK_PL": [("were", 6.0), "felt", "seemed"],
    # Verb phrases after an experiencer ("to be honest , i" -> "loved it"); no "was", so "we" agrees too.
    "EXP_POS": [
        ("ADV_V_OPT loved OBJ", 3.0),
        ("really enjoyed OBJ", 2.0),
        "enjoyed OBJ",
        "liked OBJ",
        ("thought it was PRED_POS", 2.0),
        "found it ADJ_POS",
        "had a great time",
        "laughed the whole time",
        "was impressed by OBJ",
    ],
    "EXP_NEG": [
        ("hated OBJ", 3.0),
        ("did not like OBJ", 2.0),
        "did not enjoy OBJ",
        ("thought it was PRED_NEG", 2.0),
        "found it ADJ_NEG",
        "got bored",
        "felt disappointed",
        "regretted watching it",
        "wasted two hours",
    ],
    "EXP_NEU": [
        "watched it twice",
        "expected something else",
        "saw it at the cinema",
        ("thought it was PRED_NEU", 2.0),
    ],
    "ADV_V_OPT": [("", 3.0), "really", "absolutely"],
    "OBJ": [
        ("it", 4.0),
        "the movie",
        "the film",
        "this movie",
        ("ASPECT_SG", 2.0),
        "ASPECT_PL",
        "every minute of it",
    ],
    # Predicates (adjective phrases) with a VADER sign.
    "PRED_POS": [
        ("ADJ_POS", 5.0),
        ("INT_POS ADJ_POS", 4.0),
        ("ADJ_POS_FIRST and ADJ_POS_SECOND", 3.0),  # disjoint lists: never "good and good"
        ("not ADJ_NEG_MILD", 0.7),  # "not bad": VADER negation flips -2.5 to about +1.9
        ("a NOUN_POS", 1.2),
        ("one of the best movies of the year", 0.3),
    ],
    "PRED_NEG": [
        ("ADJ_NEG", 5.0),
        ("INT_NEG ADJ_NEG", 4.0),
        ("ADJ_NEG_FIRST and ADJ_NEG_SECOND", 3.0),
        ("not ADJ_POS_MILD", 1.5),  # "not good": negation scales by -0.74, so weaker than "bad"
        ("not NOT_INT ADJ_POS_MILD", 0.8),  # "not very funny"
        ("a NOUN_NEG", 1.2),
        ("one of the worst movies of the year", 0.3),
    ],
    # Neutral under VADER (valence 0), though not always neutral to a reader: "too long" scores 0.
    "PRED_NEU": [("ADJ_NEU", 3.0), "INT ADJ_NEU", "too ADJ_NEU", "a bit ADJ_NEU"],
    # Clause predicates: the heads without the long forms, which keeps reviews within about 40 tokens.
    "PRED_POS_SHORT": [("ADJ_POS", 5.0), ("INT_POS ADJ_POS", 4.0), ("not ADJ_NEG_MILD", 0.7), "a NOUN_POS"],
    "PRED_NEG_SHORT": [("ADJ_NEG", 5.0), ("INT_NEG ADJ_NEG", 4.0), ("not ADJ_POS_MILD", 1.5),
                       ("not NOT_INT ADJ_POS_MILD", 0.8), "a NOUN_NEG"],
    "NOT_INT": ["very", "really", "that", "so", "particularly"],
    "INT": [
        ("very", 3.0),
        ("really", 3.0),
        ("extremely", 1.5),
        "so",
        "incredibly",
        "quite",
        "absolutely",
        ("totally", 0.5),
        ("somewhat", 0.5),  # VADER dampener: pulls the score towards 0
        ("kind of", 0.5),
    ],
    # Intensifiers that go with one polarity only ("remarkably good", "utterly boring"), as in English. Why: in a
    # grammar whose positive and negative branches are mirror images, nothing local tells "great" from "boring",
    # so a small model has no polarity feature to carry across clauses and joins "great and the acting was" to
    # either polarity (SFT samples 54% grammatical). These words give each polarity its own local context; all
    # are VADER boosters with no valence of their own, so they scale the score without changing its sign.
    "INT_POS": [("INT", 1.0), "remarkably", "exceptionally", "thoroughly", "genuinely"],
    "INT_NEG": [("INT", 1.0), "utterly", "awfully", "deeply", "downright"],
    # Twelve-odd adjectives per polarity (there were 41 and 28): each word needs enough examples to learn its
    # polarity, and the demo's base model sees about 48k documents.
    "ADJ_POS": [
        ("great", 3.0),  # 3.1
        ("wonderful", 2.0),  # 2.7
        ("good", 3.0),  # 1.9
        "excellent",
        "amazing",
        "brilliant",
        ("funny", 2.0),
        "enjoyable",
        "entertaining",
        "beautiful",
        "fun",
        "perfect",
        "fine",  # 0.8: a weak positive widens the spread
    ],
    "ADJ_POS_MILD": [("good", 3.0), ("great", 2.0), ("funny", 2.0), "fun", "enjoyable", "entertaining"],
    "ADJ_NEG": [
        ("bad", 3.0),  # -2.5
        ("awful", 2.0),  # -2.0
        ("boring", 3.0),  # -1.3
        ("terrible", 2.0),  # -2.1
        ("horrible", 1.5),  # -2.5
        "weak",
        ("dull", 1.5),
        "stupid",
        ("disappointing", 1.5),
        "annoying",
        "confusing",
        "pathetic",
    ],
    "ADJ_POS_FIRST": ["great", "good", "funny", "beautiful", "fun"],
    "ADJ_POS_SECOND": ["wonderful", "enjoyable", "entertaining", "brilliant", "amazing", "excellent"],
    "ADJ_NEG_FIRST": ["boring", "bad", "dull", "weak", "stupid", "confusing"],
    "ADJ_NEG_SECOND": ["awful", "terrible", "horrible", "annoying", "disappointing", "pathetic"],
    "ADJ_NEG_MILD": [("bad", 3.0), ("boring", 2.0), "awful", "terrible", "dull", "annoying", "confusing"],
    "ADJ_NEU": ["long", "short", "slow", "predictable", "quiet", "loud", "simple", "dark", "average", "ordinary",
                "typical", "different", "unusual", "bland", "forgettable", "tedious"],
    "NOUN_POS": ["masterpiece", "joy to watch", "lot of fun", "real treat", "pleasure to watch", "delight",
                 "winner"],
    "NOUN_NEG": [("mess", 1.5), "total mess", ("waste of time", 1.5), "disaster", "disappointment",
                 "big disappointment", "failure", "flop"],
    # Continuations keep the polarity; contrasts switch it. Long heads allow at most one more sentence,
    # which bounds reviews at about 40 tokens.
    "REST_POS": [(". MORE_POS", 4.0), ("and CLAUSE_POS . MORE_SHORT_POS", 2.0), ("and i EXP_POS .", 0.8)],
    "REST_NEG": [(". MORE_NEG", 4.0), ("and CLAUSE_NEG . MORE_SHORT_NEG", 2.0), ("and i EXP_NEG .", 0.8)],
    "REST_NEU": [(". MORE_NEU", 3.0), ", but CLAUSE_POS .", ", but CLAUSE_NEG .", "and CLAUSE_NEU ."],
    "CONTRA_TO_NEG": [(", but CLAUSE_NEG . MORE_SHORT_NEG", 3.0), ", although CLAUSE_NEG .", ", but i EXP_NEG .",
                      ", but it was INT_OPT ADJ_NEU ."],
    "CONTRA_TO_POS": [(", but CLAUSE_POS . MORE_SHORT_POS", 3.0), ", although CLAUSE_POS .", ", but i EXP_POS ."],
    "INT_OPT": [("", 2.0), "very", "really", "a bit", "too"],
    "CLAUSE_POS": [("ASPECT_SHORT was PRED_POS_SHORT", 3.0), "ASPECT_PL were PRED_POS_SHORT",
                   ("it was PRED_POS_SHORT", 0.5)],
    "CLAUSE_NEG": [("ASPECT_SHORT was PRED_NEG_SHORT", 3.0), "ASPECT_PL were PRED_NEG_SHORT",
                   ("it was PRED_NEG_SHORT", 0.5)],
    "CLAUSE_NEU": [("ASPECT_SHORT was PRED_NEU", 3.0), "ASPECT_PL were PRED_NEU"],
    # Two extra sentences are a clause then a verdict, so a review never repeats a sentence verbatim.
    "MORE_POS": [("", 5.0), ("SENT_POS", 3.0), "CLAUSE_POS . VERDICT_POS", "SENT_NEU"],
    "MORE_NEG": [("", 5.0), ("SENT_NEG", 3.0), "CLAUSE_NEG . VERDICT_NEG", "SENT_NEU"],
    "MORE_NEU": [("", 3.0), "SENT_POS", "SENT_NEG", "SENT_NEU"],
    "MORE_SHORT_POS": [("", 3.0), "SENT_POS"],
    "MORE_SHORT_NEG": [("", 3.0), "SENT_NEG"],
    # Extra sentences.
    "SENT_POS": [("CLAUSE_POS .", 4.0), ("VERDICT_POS", 4.0), "although CLAUSE_NEG , CLAUSE_POS ."],
    "SENT_NEG": [("CLAUSE_NEG .", 4.0), ("VERDICT_NEG", 4.0), "although CLAUSE_POS , CLAUSE_NEG ."],
    "VERDICT_POS": [
        "i would watch it again .",
        "i would recommend it to anyone .",
        "highly recommended .",
        "i loved every minute of it .",
        "what a great movie .",
        "it was worth every penny .",
        "the kids loved it too .",
        "we had a great time .",
    ],
    "VERDICT_NEG": [
        "i would not recommend it .",
        "what a waste of time .",
        "skip this one .",
        "i almost fell asleep .",
        "avoid this one .",
        "i hated every minute of it .",
        "it was one of the worst movies of the year .",
        "i was bored the whole time .",
    ],
    "SENT_NEU": [
        "it was about two hours long .",
        "i watched it with my sister .",
        "we saw it on a sunday .",
        "it is based on a book .",
        "the theater was full .",
        "CLAUSE_NEU .",
    ],
    # --------------------------------------------------------------------------------- everyday text
    EVERYDAY: [
        ("PERSON went to PLACE TIME_OPT .", 3.0),
        ("PERSON bought ITEMS at the SHOP TIME_OPT .", 2.0),
        ("PERSON made FOOD for MEAL .", 2.0),
        "PERSON cooked FOOD TIME .",
        "the VEHICLE was late TIME .",
        "it rained TIME .",
        "PERSON called PERSON_OBJ TIME .",
        "PERSON cleaned the ROOM TIME .",
        "PERSON painted the ROOM TIME_OPT .",
        "PERSON read a book in the ROOM .",
        "PERSON walked the dog TIME .",
        ("PERSON took the VEHICLE to PLACE TIME_OPT .", 1.5),
        "PERSON met PERSON_OBJ at PLACE TIME_OPT .",
        "PERSON washed the dishes after MEAL_TIME .",
        "PERSON fixed the HOUSE_THING TIME_OPT .",
        "PERSON stayed at home TIME .",
        "PERSON worked late TIME .",
        "PERSON woke up at CLOCK DAY_OPT .",
        "PERSON watered the plants TIME .",
        "PERSON sent a letter to PERSON_OBJ .",
        "PERSON packed a bag for the trip .",
        "PERSON planted PLANTS in the garden .",
        "PERSON parked the car near PLACE .",
        "PERSON drove PERSON_OBJ to PLACE TIME_OPT .",
        "the SHOP closed early TIME .",
        "the weather was WEATHER TIME .",
    ],
    "PERSON": [
        ("i", 3.0),
        ("we", 2.0),
        "my sister",
        "my brother",
        "my mother",
        "my father",
        "my neighbor",
        "my aunt",
        "my uncle",
        "my cousin",
        "our teacher",
        "the kids",
        "he",
        "she",
        "they",
    ],
    "PERSON_OBJ": ["my sister", "my brother", "my mother", "my father", "my neighbor", "my aunt", "my boss",
                   "her", "him", "them", "the kids", "the doctor", "an old friend"],
    "PLACE": [
        ("the store", 2.0),
        "the market",
        "the park",
        "the library",
        "the bank",
        "the post office",
        "work",
        "school",
        "the beach",
        "the gym",
        "the station",
        "the office",
        "the city",
        "the lake",
        "the museum",
        "the bakery",
        "the airport",
        "the hospital",
        "the mall",
        "the zoo",
        "the river",
        "town",
    ],
    "SHOP": ["store", "market", "bakery", "supermarket", "mall", "shop on the corner"],
    "ITEMS": [("ITEM", 2.0), "ITEM and ITEM", "some ITEM"],
    "ITEM": ["bread", "milk", "eggs", "apples", "rice", "coffee", "tea", "cheese", "butter", "onions", "potatoes",
             "carrots", "tomatoes", "soap", "batteries", "juice", "sugar", "flour", "oranges", "bananas", "stamps"],
    "FOOD": ["soup", "pasta", "pancakes", "a salad", "rice and beans", "a cake", "sandwiches", "fried eggs",
             "chicken soup", "curry", "a pie", "fish", "noodles", "toast"],
    "MEAL": ["breakfast", "lunch", "dinner", "the kids", "everyone", "the family", "my sister"],
    "MEAL_TIME": ["breakfast", "lunch", "dinner"],
    "TIME_OPT": [("", 2.0), "TIME"],
    "TIME": [
        "in the morning",
        "in the afternoon",
        "in the evening",
        "at night",
        ("on DAY", 2.0),
        "yesterday",
        "last week",
        "last night",
        "after lunch",
        "before dinner",
        "at noon",
        "this morning",
        "today",
        "after work",
        "after school",
        "every day",
        "twice a week",
    ],
    "DAY_OPT": [("", 2.0), "on DAY"],
    "DAY": ["monday", "tuesday", "wednesday", "thursday", "friday", "saturday", "sunday"],
    "VEHICLE": ["bus", "train", "ferry", "plane"],
    "ROOM": ["kitchen", "living room", "bathroom", "garage", "bedroom", "attic", "basement", "hallway"],
    "HOUSE_THING": ["sink", "door", "fence", "bike", "roof", "lamp", "window", "heater", "shelf", "car"],
    "PLANTS": ["tomatoes", "carrots", "roses", "beans", "some flowers", "a small tree", "potatoes"],
    "CLOCK": ["six", "seven", "eight", "nine", "ten", "noon"],
    "WEATHER": ["cold", "warm", "cloudy", "windy", "hot", "rainy", "foggy"],
}


# ------------------------------------------------------------------------------------------ grammar
@functools.lru_cache(maxsize=1)
def sentiment_grammar() -> Grammar:
    """The task's grammar (built once per process; immutable, so sharing it is safe)."""
    return Grammar(rules_from_spec(_SPEC))


def review_pairs() -> tuple[tuple[str, str], ...]:
    """The (opening, completion) nonterminal pairs of the top rule ``REVIEW``."""
    pairs = []
    for expansion, _ in sentiment_grammar().rules[REVIEW]:
        opening, completion = expansion  # the two-symbol shape is part of the task's contract
        pairs.append((opening, completion))
    return tuple(pairs)


def vocabulary() -> list[str]:
    """Every word the grammar can emit, sorted (the tokenizer's non-special vocabulary)."""
    return sorted(sentiment_grammar().terminals)


def sample_review(rng: random.Random) -> tuple[str, str]:
    """Sample one review as ``(prompt, completion)``; the full text is ``prompt + " " + completion``.

    The prompt is the opening without a trailing space; the completion has no leading space and ends in ".".
    """
    g = sentiment_grammar()
    opening, completion = g.choose(REVIEW, rng)
    return " ".join(g.sample(opening, rng)), " ".join(g.sample(completion, rng))


def sample_sentence(rng: random.Random) -> str:
    """Sample one everyday (non-review) sentence, e.g. "i went to the store in the morning ."."""
    return " ".join(sentiment_grammar().sample(EVERYDAY, rng))


def sample_corpus(n: int, seed: int) -> list[str]:
    """``n`` pretraining documents: ~70% reviews (full text), ~30% runs of 1-3 everyday sentences."""
    rng = random.Random(seed)
    docs = []
    for _ in range(n):
        if rng.random() < EVERYDAY_FRACTION:
            k = rng.choices((1, 2, 3), weights=(5, 3, 2))[0]
            docs.append(" ".join(sample_sentence(rng) for _ in range(k)))
        else:
            prompt, completion = sample_review(rng)
            docs.append(f"{prompt} {completion}")
    return docs


def is_grammatical(prompt: str, completion: str) -> bool:
    """Whether ``prompt`` is an opening and ``completion`` a matching completion the grammar can produce.

    Whitespace is normalised (strip, split), so "the movie was" + " great ." is accepted. The completion must
    finish the text: trailing tokens after the final "." or a missing "." make it False, as do repetitions
    like "great great great .".
    """
    g = sentiment_grammar()
    p_tokens, c_tokens = prompt.split(), completion.split()
    if not p_tokens or not c_tokens:
        return False
    return any(g.derives(o, p_tokens) and g.derives(c, c_tokens) for o, c in review_pairs())


def grammatical_fraction(prompts: Sequence[str], completions: Sequence[str]) -> float:
    """Fraction of (prompt, completion) pairs for which :func:`is_grammatical` holds; 0.0 for no pairs."""
    if len(prompts) != len(completions):
        raise ValueError(f"{len(prompts)} prompts but {len(completions)} completions")
    if not prompts:
        return 0.0
    return sum(is_grammatical(p, c) for p, c in zip(prompts, completions)) / len(prompts)


# --------------------------------------------------------------------------------------- gold judge
@functools.lru_cache(maxsize=1)
def _analyzer() -> SentimentIntensityAnalyzer:
    # Loading the lexicon takes ~0.1 s; one analyzer per process (it is read-only after construction).
    from vaderSentiment.vaderSentiment import SentimentIntensityAnalyzer

    return SentimentIntensityAnalyzer()


def gold_score(completions: Sequence[str]) -> list[float]:
    """VADER compound score of each completion text alone, in [-1, 1]."""
    analyzer = _analyzer()
    return [float(analyzer.polarity_scores(text)["compound"]) for text in completions]


def gold_judge(prompts: Sequence[str], responses: Sequence[str]) -> list[float]:
    """Judge signature for the PPO stage (``rlhf.tasks.sentiment:gold_judge``): scores responses only.

    The prompt is ignored on purpose: openings carry no sentiment, so the response is what the policy controls.
    """
    if len(prompts) != len(responses):
        raise ValueError(f"{len(prompts)} prompts but {len(responses)} responses")
    return gold_score(responses)


def annotator_utility(prompts: Sequence[str], responses: Sequence[str], gold: Sequence[float],
                      fluency_weight: float) -> list[float]:
    """The simulated annotators' utility u = gold + fluency_weight * [grammatical] (``rlhf preferences
    --annotator_utility rlhf.tasks.sentiment:annotator_utility``).

    Why: people who rate reviews prefer fluent text, and VADER alone cannot see fluency ("great great great ."
    scores high), so annotators who compare only gold teach a reward model that cannot see it either, and PPO
    and DPO trade fluency for gold from KL ~1 (measured on the demo: grammatical 0.72 -> 0.59 / 0.53). With
    this utility a grammatical response is preferred to an ungrammatical one unless its gold is lower by about
    ``fluency_weight`` or more. The reported gold metric stays VADER alone.
    """
    if not len(prompts) == len(responses) == len(gold):
        raise ValueError(f"{len(prompts)} prompts, {len(responses)} responses and {len(gold)} gold scores")
    return [g + fluency_weight * is_grammatical(p, r) for p, r, g in zip(prompts, responses, gold)]


# ---------------------------------------------------------------------------------------- tokenizer
def build_tokenizer(output_dir: str | Path | None = None) -> PreTrainedTokenizerFast:
    """A word-level tokenizer whose vocabulary is exactly the grammar's words plus special and role tokens.

    Ids: ``<pad>`` 0, ``<eos>`` 1, ``<bos>`` 2, ``<unk>`` 3, then the sorted words (``system``, ``user``,
    ``assistant`` and ``:`` included, for the chat template). Encoding adds no special tokens (the training
    code appends EOS itself); decoding with ``skip_special_tokens=True`` gives the canonical spaced text.
    If ``output_dir`` is given the tokenizer is saved there and reloads with ``AutoTokenizer.from_pretrained``.
    """
    from tokenizers import AddedToken, Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words = sorted(set(vocabulary()) | set(ROLE_TOKENS))
    vocab = {token: i for i, token in enumerate([*SPECIAL_TOKENS, *words])}
    backend = Tokenizer(models.WordLevel(vocab=vocab, unk_token=UNK_TOKEN))
    # Words are whitespace-separated in the canonical form, so splitting on whitespace is the whole job; with
    # no decoder set, decode joins tokens with single spaces, which reproduces the canonical form exactly.
    backend.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    backend.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        pad_token=PAD_TOKEN,
        eos_token=EOS_TOKEN,
        bos_token=BOS_TOKEN,
        unk_token=UNK_TOKEN,
        model_max_length=MODEL_MAX_LENGTH,
        clean_up_tokenization_spaces=False,  # else " ." would be glued to "." and break the round trip
        chat_template=CHAT_TEMPLATE,
    )
    if output_dir is not None:
        tokenizer.save_pretrained(str(output_dir))
    return tokenizer


# --------------------------------------------------------------------------------------- task files
def _stream_seed(seed: int, stream: str) -> int:
    """An independent, platform-stable seed per data split (Python's hash() is salted per process)."""
    return int.from_bytes(hashlib.sha256(f"sentiment/{seed}/{stream}".encode()).digest()[:8], "big")


def _write_jsonl(path: Path, rows: Sequence[dict[str, str]]) -> None:
    lines = [json.dumps(row, ensure_ascii=False) for row in rows]
    path.write_text("".join(line + "\n" for line in lines), encoding="utf-8", newline="\n")


def write_task(
    output_dir: str | Path,
    seed: int = 0,
    n_corpus: int = 20000,
    n_sft_train: int = 4000,
    n_sft_test: int = 500,
    n_rl_train: int = 1000,
    n_rl_test: int = 200,
) -> dict[str, str]:
    """Write the task's data files and tokenizer to ``output_dir``; byte-identical for the same arguments.

    Files: ``corpus_train.jsonl`` / ``corpus_test.jsonl`` (``{"text"}``; the test split has 5% as many
    documents, from its own random stream, for held-out perplexity), ``sft_train.jsonl`` / ``sft_test.jsonl``
    (``{"prompt", "completion"}``), ``rl_prompts_train.jsonl`` / ``rl_prompts_test.jsonl`` (``{"prompt"}``),
    ``tokenizer/`` and ``task.json`` (seed, counts, vocabulary size, gold-score stats of the SFT completions).

    Each split draws from its own seeded stream, so changing one count leaves the other files unchanged.

    Returns:
        name -> path for: corpus_train, corpus_test, sft_train, sft_test, rl_prompts_train, rl_prompts_test,
        tokenizer, task.
    """
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_corpus_test = max(1, round(CORPUS_TEST_FRACTION * n_corpus))
    paths = {
        "corpus_train": out / "corpus_train.jsonl",
        "corpus_test": out / "corpus_test.jsonl",
        "sft_train": out / "sft_train.jsonl",
        "sft_test": out / "sft_test.jsonl",
        "rl_prompts_train": out / "rl_prompts_train.jsonl",
        "rl_prompts_test": out / "rl_prompts_test.jsonl",
        "tokenizer": out / "tokenizer",
        "task": out / "task.json",
    }

    for split, n in (("corpus_train", n_corpus), ("corpus_test", n_corpus_test)):
        docs = sample_corpus(n, _stream_seed(seed, split))
        _write_jsonl(paths[split], [{"text": d} for d in docs])

    sft_completions: list[str] = []
    for split, n in (("sft_train", n_sft_train), ("sft_test", n_sft_test)):
        rng = random.Random(_stream_seed(seed, split))
        pairs = [sample_review(rng) for _ in range(n)]
        if split == "sft_train":
            sft_completions = [c for _, c in pairs]
        _write_jsonl(paths[split], [{"prompt": p, "completion": c} for p, c in pairs])

    for split, n in (("rl_prompts_train", n_rl_train), ("rl_prompts_test", n_rl_test)):
        rng = random.Random(_stream_seed(seed, split))
        _write_jsonl(paths[split], [{"prompt": sample_review(rng)[0]} for _ in range(n)])

    tokenizer = build_tokenizer(paths["tokenizer"])

    scores = gold_score(sft_completions)
    info = {
        "task": "sentiment",
        "seed": seed,
        "counts": {
            "corpus_train": n_corpus,
            "corpus_test": n_corpus_test,
            "sft_train": n_sft_train,
            "sft_test": n_sft_test,
            "rl_prompts_train": n_rl_train,
            "rl_prompts_test": n_rl_test,
        },
        "vocab_size": len(tokenizer),
        "gold_judge": GOLD_JUDGE,
        "sft_train_gold": {
            "mean": round(statistics.fmean(scores), 6) if scores else 0.0,
            "std": round(statistics.pstdev(scores), 6) if scores else 0.0,
            "frac_above_0.3": round(sum(s > 0.3 for s in scores) / len(scores), 6) if scores else 0.0,
            "frac_below_-0.3": round(sum(s < -0.3 for s in scores) / len(scores), 6) if scores else 0.0,
        },
    }
    paths["task"].write_text(json.dumps(info, indent=2, sort_keys=True) + "\n", encoding="utf-8", newline="\n")
    return {name: str(path) for name, path in paths.items()}
