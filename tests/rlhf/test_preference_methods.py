"""KTO (`rlhf kto`), the reference-free DPO kinds (`rlhf dpo --loss_type orpo|simpo`) and online DPO
(`rlhf online_dpo`) on a tiny model: data paths, the step-0 identities, a few steps (finite loss, parameters
changed, model directories written, reload identical)."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
import torch

from rl_core.infra.runs import read_metrics
from rl_core.preference import kto_loss, orpo_loss, simpo_loss
from rlhf.commands.dpo import DPOConfig, pair_logps, train_dpo
from rlhf.commands.kto import KTOCollator, KTOConfig, build_kto_dataset, kto_batch_loss, train_kto
from rlhf.commands.online_dpo import OnlineDPOConfig, train_online_dpo
from rlhf.models import load_causal_lm, load_tokenizer
from rlhf.pairs import PreferenceCollator, build_preference_dataset
from tests.conftest import write_jsonl


def _pairs(n: int, seed: int) -> list[dict[str, str]]:
    from rlhf.tasks.sentiment import sample_review

    rng = random.Random(seed)
    rows = []
    while len(rows) < n:
        prompt, a = sample_review(rng)
        _, b = sample_review(rng)
        if a != b:
            rows.append({"prompt": prompt, "chosen": " " + a, "rejected": " " + b})
    return rows


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("prefs")
    pairs = _pairs(24, 1)
    unpaired = [{"prompt": p["prompt"], "completion": p[s], "label": s == "chosen"} for p in pairs
                for s in ("chosen", "rejected")]
    return {"pairs": str(write_jsonl(d / "pairs.jsonl", pairs)),
            "test_pairs": str(write_jsonl(d / "test.jsonl", _pairs(8, 2))),
            "unpaired": str(write_jsonl(d / "unpaired.jsonl", unpaired)),
            "prompts": str(write_jsonl(d / "prompts.jsonl", [{"prompt": p["prompt"]} for p in pairs]))}


def _weights(path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(Path(path) / "model.safetensors"))


def _changed(a, b) -> bool:
    wa, wb = _weights(a), _weights(b)
    return any(not torch.equal(wa[k], wb[k]) for k in wa)


# ------------------------------------------------------------------------------------------------- KTO
def test_kto_data_unpairs_pairs_and_reads_unpaired_rows(data, tokenizer):
    from_pairs, s1 = build_kto_dataset(data["pairs"], tokenizer)
    from_rows, s2 = build_kto_dataset(data["unpaired"], tokenizer)
    assert (s1["format"], s2["format"]) == ("pairs", "unpaired")
    assert from_pairs == from_rows  # the same examples, in the same order
    assert s1["desirable"] == s1["undesirable"] == 24
    assert all(ex["completion_ids"][-1] == tokenizer.eos_token_id for ex in from_rows)


def test_kto_collator_rotates_completions(data, tokenizer):
    examples, _ = build_kto_dataset(data["unpaired"], tokenizer)
    batch = KTOCollator(tokenizer.pad_token_id, max_length=64)(examples[:3])
    for i in range(3):
        prev = examples[(i - 1) % 3]
        n = len(examples[i]["prompt_ids"]) + len(prev["completion_ids"])
        want = examples[i]["prompt_ids"] + prev["completion_ids"]
        assert batch["kl_input_ids"][i, :n].tolist() == want
        assert batch["kl_response_mask"][i].sum().item() == len(prev["completion_ids"])
    assert batch["label"].dtype == torch.bool


def test_kto_loss_at_the_start_is_one_half(data, tiny_model_dir, tokenizer):
    """policy == reference: every implied reward is 0 and z0 = 0, so each loss is w * (1 - sigmoid(0))."""
    model = load_causal_lm(str(tiny_model_dir), tokenizer)
    examples, _ = build_kto_dataset(data["unpaired"], tokenizer)
    batch = KTOCollator(tokenizer.pad_token_id, 64)(examples[:8])
    loss, stats = kto_batch_loss(model, model, batch, beta=0.1, loss_type="kto", desirable_weight=1.0,
                                 undesirable_weight=1.0)
    assert loss.item() == pytest.approx(0.5, abs=1e-6)
    assert stats["kl"] == pytest.approx(0.0, abs=1e-6)
    # the same through the core loss on separately computed log-probs
    assert kto_loss(torch.zeros(8), torch.zeros(8), batch["label"], 0.1)[0].item() == pytest.approx(0.5)


def test_kto_smoke_run(data, tiny_model_dir, tmp_path):
    out = tmp_path / "kto"
    cfg = KTOConfig(output_dir=str(out), model=str(tiny_model_dir), train_data=data["pairs"],
                    eval_data=data["test_pairs"], batch_size=8, max_steps=3, save_every=3, eval_every=3, log_every=1,
                    lr=5e-3, warmup_ratio=0.0, lr_scheduler="constant", tensorboard=False, max_length=64)
    summary = train_kto(cfg)
    rows = [r for r in read_metrics(out) if "train/loss" in r]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert rows[0]["train/loss"] == pytest.approx(0.5, abs=1e-5)
    assert all(math.isfinite(r["train/loss"]) for r in rows)
    for k in ("kl", "rewards/chosen", "rewards/rejected", "rewards/margins", "logps/chosen", "logps/rejected"):
        assert k in rows[-1]
    assert summary["initial_eval"]["eval/loss"] == pytest.approx(0.5, abs=1e-5)
    assert (out / "models" / "step-0000003" / "model.safetensors").is_file()
    assert _changed(out, tiny_model_dir)
    assert not _changed(out, out / "models" / "step-0000003")  # the final model is the last saved one


def test_kto_config_errors(data, tiny_model_dir):
    from rl_core.infra.config import ConfigError

    with pytest.raises(ConfigError, match="kind|loss_type"):
        KTOConfig(model=str(tiny_model_dir), loss_type="bco")
    with pytest.raises(ConfigError, match="batch_size"):
        KTOConfig(model=str(tiny_model_dir), batch_size=1)


# --------------------------------------------------------------------------------- ORPO / SimPO in dpo
@pytest.mark.parametrize("loss_type,beta", [("orpo", 0.5), ("simpo", 2.0)])
def test_reference_free_kinds_train_without_a_reference(data, tiny_model_dir, tokenizer, tmp_path, loss_type, beta):
    out = tmp_path / loss_type
    cfg = DPOConfig(output_dir=str(out), model=str(tiny_model_dir), train_data=data["pairs"],
                    eval_data=data["test_pairs"], loss_type=loss_type, beta=beta, batch_size=4, max_steps=3,
                    save_every=3, eval_every=3, log_every=1, lr=5e-3, warmup_ratio=0.0, lr_scheduler="constant",
                    tensorboard=False, max_length=64)
    summary = train_dpo(cfg)
    assert summary["reference_model_loaded"] is False
    rows = [r for r in read_metrics(out) if "train/loss" in r]
    assert all(math.isfinite(r["train/loss"]) for r in rows) and len(rows) == 3
    assert _changed(out, tiny_model_dir)
    # the step-0 held-out loss is the core loss on the starting model's log-probs
    model = load_causal_lm(str(tiny_model_dir), tokenizer)
    examples, _ = build_preference_dataset(data["test_pairs"], tokenizer, max_length=64)
    with torch.no_grad():
        lp = pair_logps(model, PreferenceCollator(tokenizer.pad_token_id)(examples))
    args = (lp["chosen_logps"], lp["rejected_logps"], lp["chosen_lengths"], lp["rejected_lengths"])
    per_pair = [(orpo_loss(*(a[i:i + 1] for a in args), beta) if loss_type == "orpo"
                 else simpo_loss(*(a[i:i + 1] for a in args), beta, cfg.simpo_gamma))[0].item()
                for i in range(len(examples))]
    assert summary["initial_eval"]["eval/loss"] == pytest.approx(sum(per_pair) / len(per_pair), abs=1e-5)


# ------------------------------------------------------------------------------------------ online DPO
def test_online_dpo_smoke_run(data, tiny_model_dir, tmp_path):
    out = tmp_path / "online"
    cfg = OnlineDPOConfig(output_dir=str(out), model=str(tiny_model_dir), reward_model="rlhf.tasks.sentiment:gold_judge",
                          train_prompts=data["prompts"], batch_size=4, max_steps=3, save_every=3, log_every=1,
                          lr=5e-3, warmup_ratio=0.0, lr_scheduler="constant", tensorboard=False, max_new_tokens=8)
    summary = train_online_dpo(cfg)
    rows = [r for r in read_metrics(out) if "train/loss" in r]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert rows[0]["train/loss"] == pytest.approx(math.log(2), abs=1e-5)  # policy == reference at step 1
    for k in ("rewards/margins", "objective/scores", "objective/score_margin", "objective/kl", "val/response_length"):
        assert k in rows[-1]
    assert all(r["objective/score_margin"] >= 0 for r in rows)  # chosen is the higher-scored sample
    assert summary["models"]["3"].endswith("step-0000003")
    assert _changed(out, tiny_model_dir)


def test_online_dpo_resume_draws_the_same_samples(data, tiny_model_dir, tmp_path):
    kw = dict(model=str(tiny_model_dir), reward_model="rlhf.tasks.sentiment:gold_judge", train_prompts=data["prompts"],
              batch_size=4, max_steps=4, save_every=2, log_every=1, lr=5e-3, warmup_ratio=0.0,
              lr_scheduler="constant", tensorboard=False, max_new_tokens=8)
    train_online_dpo(OnlineDPOConfig(output_dir=str(tmp_path / "full"), **kw))
    train_online_dpo(OnlineDPOConfig(output_dir=str(tmp_path / "cut"), **{**kw, "max_steps": 2}))
    train_online_dpo(OnlineDPOConfig(output_dir=str(tmp_path / "cut"), **kw), resume=True)
    assert not _changed(tmp_path / "full", tmp_path / "cut")
