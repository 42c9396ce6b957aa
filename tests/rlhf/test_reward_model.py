"""The reward-model API and the pooling contract: scores read at the last real token for both padding sides,
identical after save + reload in plain transformers, independent of batch size and order."""

import math

import pytest
import torch

from rl_core.infra.config import UserError
from rlhf.data import pad_sequences
from rlhf.models import build_tiny_lm, load_reward_model, save_model
from rlhf.reward_model import RewardModel, reward_scores
from rlhf.sequence import last_token_index, position_ids_from_mask
from rlhf.tasks.sentiment import build_tokenizer

TEXTS = ["the movie was great . <eos>", "i hated it <eos>", "honestly , the plot was very very boring and dull . <eos>"]


@pytest.fixture(scope="module")
def tok():
    return build_tokenizer()


def _reward_dir(tmp_path_factory, tok, arch):
    """A tiny causal LM saved, then loaded as a reward model with a non-trivial random head and saved again."""
    root = tmp_path_factory.mktemp(f"rm_{arch}")
    lm = build_tiny_lm(tok, arch, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, seed=0)
    save_model(lm, tok, root / "lm")
    rm = load_reward_model(str(root / "lm"), tok)
    torch.manual_seed(0)
    torch.nn.init.normal_(rm.score.weight)  # HF's 0.02-std init gives near-zero, hard-to-compare scores
    save_model(rm, tok, root / "rm")
    return root / "rm"


@pytest.fixture(scope="module", params=["llama", "gpt2"])
def rm_dir(request, tmp_path_factory, tok):
    return _reward_dir(tmp_path_factory, tok, request.param)


def _batch(tok, texts, side):
    ids = [tok(t, add_special_tokens=False)["input_ids"] for t in texts]
    return pad_sequences(ids, tok.pad_token_id, side), pad_sequences([[1] * len(i) for i in ids], 0, side)


def test_pooling_reads_the_last_real_token_for_both_padding_sides(rm_dir, tok):
    model = load_reward_model(str(rm_dir), tok).eval()
    singles = []
    with torch.no_grad():
        for t in TEXTS:  # unpadded, one at a time: the reference
            ids = torch.tensor([tok(t, add_special_tokens=False)["input_ids"]])
            singles.append(float(model(input_ids=ids).logits[0, 0]))
        for side in ("left", "right"):
            ids, mask = _batch(tok, TEXTS, side)
            scores = reward_scores(model, ids, mask)
            assert scores.tolist() == pytest.approx(singles, abs=1e-5), side
            # and equal to reading the head ourselves at rlhf.sequence.last_token_index
            hidden = model.base_model(input_ids=ids, attention_mask=mask,
                                      position_ids=position_ids_from_mask(mask)).last_hidden_state
            manual = model.score(hidden[torch.arange(len(TEXTS)), last_token_index(mask)])[:, 0]
            assert manual.tolist() == pytest.approx(singles, abs=1e-5), side


def test_saved_reward_model_is_plain_transformers_and_scores_identically(rm_dir, tok):
    from transformers import AutoModelForSequenceClassification, AutoTokenizer

    plain = AutoModelForSequenceClassification.from_pretrained(str(rm_dir)).eval()
    plain_tok = AutoTokenizer.from_pretrained(str(rm_dir))
    assert plain.config.num_labels == 1 and plain.config.pad_token_id == tok.pad_token_id
    assert plain.config.architectures[0].endswith("ForSequenceClassification")
    rm = RewardModel.from_pretrained(str(rm_dir), device="cpu")
    prompts, responses = ["the movie was", "i thought the acting"], ["great .", "was awful and boring ."]
    ours = rm.score(prompts, responses)
    plain_tok.padding_side = "right"
    texts = [f"{p} {r} {plain_tok.eos_token}" for p, r in zip(prompts, responses)]
    enc = plain_tok(texts, return_tensors="pt", padding=True, add_special_tokens=False)
    with torch.no_grad():
        theirs = plain(**enc).logits[:, 0].tolist()  # right padding: no position ids needed
    # to float32 rounding (scores near 10, whose spacing is 1e-6; the lean forward's last layer attends from
    # the read position alone, another summation order than the full layer's)
    assert ours == pytest.approx(theirs, abs=1e-5)


def test_api_score_texts_prefer_batching_and_order(rm_dir, tok):
    from rlhf import RewardModel as Exported

    assert Exported is RewardModel
    rm = RewardModel.from_pretrained(str(rm_dir), device=None)
    assert rm.device.type in ("cpu", "cuda") and not rm.model.training
    prompts = ["the movie was", "i thought the acting", "to be honest , i", "the plot"]
    responses = ["great .", "was awful .", "loved it and the music was very good .", "made no sense ."]
    base = rm.score(prompts, responses, batch_size=32)
    assert all(isinstance(s, float) and math.isfinite(s) for s in base)
    assert rm.score(prompts, responses, batch_size=1) == pytest.approx(base, abs=1e-5)
    assert rm.score(prompts[::-1], responses[::-1], batch_size=3) == pytest.approx(base[::-1], abs=1e-5)
    assert rm(prompts, responses) == pytest.approx(base, abs=1e-6)
    # a whole text scores like an empty prompt plus the text as the response; for this word-level tokenizer
    # that equals prompt + " " + response
    whole = rm.score_texts([f"{p} {r}" for p, r in zip(prompts, responses)])
    assert whole == pytest.approx(base, abs=1e-5)
    p = rm.prefer("the movie was", "great .", "awful .")
    ra, rb = rm.score(["the movie was"] * 2, ["great .", "awful ."])
    assert p == pytest.approx(1 / (1 + math.exp(-(ra - rb))))
    assert rm.prefer("the movie was", "awful .", "great .") == pytest.approx(1 - p)


def test_conversational_prompt_and_long_inputs(rm_dir, tok):
    rm = RewardModel.from_pretrained(str(rm_dir), device="cpu")
    msgs = [{"role": "user", "content": "the movie was"}]
    a = rm.score([msgs], ["great ."])
    b = rm.score([msgs], [[{"role": "assistant", "content": "great ."}]])
    assert a == pytest.approx(b)
    # longer than the model's positions: the prompt is cut from the left, the response (and EOS) kept
    long_prompt = " ".join(["the movie was great and"] * 60)
    (s,) = rm.score([long_prompt], ["great ."])
    assert math.isfinite(s) and rm.max_length == 128


def test_dtype_and_argument_errors(rm_dir, tok):
    rm = RewardModel.from_pretrained(str(rm_dir), device="cpu", dtype="bfloat16")
    assert next(rm.model.parameters()).dtype == torch.bfloat16
    assert math.isfinite(rm.score(["the movie was"], ["great ."])[0])
    with pytest.raises(ValueError, match="2 prompts but 1 responses"):
        rm.score(["a", "b"], ["c"])
    with pytest.raises(TypeError, match="lists"):
        rm.score("the movie was", "great .")
    with pytest.raises(UserError, match="dtype"):
        RewardModel.from_pretrained(str(rm_dir), dtype="int3")


def test_a_causal_lm_or_missing_dir_is_refused(tmp_path, tok):
    lm = build_tiny_lm(tok, "llama", hidden_size=16, num_layers=1, num_heads=2, intermediate_size=32, seed=0)
    save_model(lm, tok, tmp_path / "lm")
    with pytest.raises(UserError, match="is not a reward model"):
        RewardModel.from_pretrained(str(tmp_path / "lm"))
    with pytest.raises(UserError, match="no such directory"):
        RewardModel.from_pretrained(str(tmp_path / "nope"))
