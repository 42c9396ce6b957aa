"""rlhf.commands.dpo: parity with TRL's DPOTrainer, padding-side independence, precompute == live reference, and a
smoke run (finite loss, ln 2 at the start, parameters changed, checkpoints and model dirs, reload, resume)."""

from __future__ import annotations

import copy
import json
import math
import random
import shutil
from pathlib import Path

import pytest
import torch

from rl_core.infra.runs import read_metrics
from rlhf.commands.dpo import DPOCollator, DPOConfig, dpo_batch_loss, pair_logps, train_dpo
from rlhf.pairs import PreferenceCollator, build_preference_dataset

TRL_METRICS = ("rewards/chosen", "rewards/rejected", "rewards/margins", "rewards/accuracies", "logps/chosen",
               "logps/rejected")


# ----------------------------------------------------------------------------- fixtures
def _pairs(n: int, seed: int) -> list[dict[str, str]]:
    """Preference pairs from the sentiment grammar: the more positive completion (VADER) is chosen.
    Responses carry a leading space, so TRL's string concatenation prompt + response tokenises like ours."""
    from rlhf.tasks.sentiment import gold_score, sample_review

    rng = random.Random(seed)
    rows: list[dict[str, str]] = []
    while len(rows) < n:
        prompt, a = sample_review(rng)
        for _ in range(50):  # a second completion of the same opening
            p2, b = sample_review(rng)
            if p2 == prompt and b != a:
                break
        else:
            continue
        ga, gb = gold_score([a, b])
        if ga == gb:
            continue
        chosen, rejected = (a, b) if ga > gb else (b, a)
        rows.append({"prompt": prompt, "chosen": " " + chosen, "rejected": " " + rejected})
    return rows


def _write_jsonl(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny Llama on the sentiment tokenizer saved as an HF dir, and train/test preference files."""
    from rlhf.models import build_tiny_lm, save_model
    from rlhf.tasks.sentiment import build_tokenizer

    root = tmp_path_factory.mktemp("dpo")
    tok = build_tokenizer()
    model = build_tiny_lm(tok, hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64, seed=0)
    save_model(model, tok, root / "model")
    train = _write_jsonl(root / "train.jsonl", _pairs(24, seed=1))
    test = _write_jsonl(root / "test.jsonl", _pairs(8, seed=2))
    return {"root": root, "model": str(root / "model"), "train": str(train), "test": str(test), "tokenizer": tok}


def _cfg(tiny, out: Path, **kw) -> DPOConfig:
    base = dict(output_dir=str(out), model=tiny["model"], train_data=tiny["train"], eval_data=tiny["test"],
                batch_size=4, max_steps=4, log_every=1, eval_every=2, save_every=2, lr=5e-3, warmup_ratio=0.0,
                lr_scheduler="constant", tensorboard=False, max_length=64)
    base.update(kw)
    return DPOConfig(**base)


def _load(path):
    from rlhf.models import load_causal_lm, load_tokenizer

    tok = load_tokenizer(path, padding_side="right")
    return load_causal_lm(path, tok), tok


def _perturbed(model, seed=0, scale=0.05):
    """A copy of ``model`` with noise on every weight, so policy != reference and the loss is not trivial."""
    pol = copy.deepcopy(model)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in pol.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return pol


# ----------------------------------------------------------------------------- TRL parity
def _trl_trainer(policy, reference, tok, rows, loss_type, beta, label_smoothing, out, sft_weight=0.0):
    from datasets import Dataset
    from trl import DPOConfig as TRLDPOConfig
    from trl import DPOTrainer

    # our sft_weight is TRL's second loss_type "sft" with loss_weights [1, w]
    losses = {"loss_type": [loss_type, "sft"], "loss_weights": [1.0, sft_weight]} if sft_weight else {
        "loss_type": [loss_type]}
    args = TRLDPOConfig(output_dir=str(out), per_device_train_batch_size=len(rows), bf16=False,
                        activation_checkpointing=False, report_to=[], use_cpu=True, max_length=64, beta=beta,
                        label_smoothing=label_smoothing, save_strategy="no",
                        logging_steps=1, disable_tqdm=True, **losses)
    return DPOTrainer(model=policy, ref_model=reference, args=args, train_dataset=Dataset.from_list(rows),
                      processing_class=tok)


# (our loss_type, TRL's loss_type, label_smoothing, pairs). TRL 1.20 has no cDPO loss_type: its "aot" loss
# is -(1-eps) log sigmoid(beta d) - eps log sigmoid(-beta d) on the SORTED batch, which for one pair is cDPO.
# The last number is sft_weight (RPO's NLL term).
PARITY_CASES = [("sigmoid", "sigmoid", 0.0, 6, 0.0), ("hinge", "hinge", 0.0, 6, 0.0), ("ipo", "ipo", 0.0, 6, 0.0),
                ("cdpo", "aot", 0.2, 1, 0.0), ("sigmoid", "sigmoid", 0.0, 6, 0.7)]


@pytest.mark.parametrize("ours,theirs,eps,n,sft_weight", PARITY_CASES)
def test_trl_parity_loss_metrics_and_grads(tiny, tmp_path, ours, theirs, eps, n, sft_weight):
    rows = _pairs(n, seed=5)
    data = _write_jsonl(tmp_path / "pairs.jsonl", rows)
    reference, tok = _load(tiny["model"])
    policy = _perturbed(reference)
    trl_policy, trl_ref = copy.deepcopy(policy), copy.deepcopy(reference)
    beta = 0.5
    trainer = _trl_trainer(trl_policy, trl_ref, tok, rows, theirs, beta, eps, tmp_path / "trl", sft_weight)

    # the same token ids: TRL's tokenisation of the text pairs equals rlhf.commands.preferences'
    examples, _ = build_preference_dataset(str(data), tok, max_length=64)
    for ex, trl_ex in zip(examples, trainer.train_dataset):
        for k in ("prompt_ids", "chosen_ids", "rejected_ids"):
            assert ex[k] == trl_ex[k], k

    # TRL: its collator and compute_loss on the whole set as one batch; metrics from trainer._metrics
    trl_batch = trainer.data_collator([trainer.train_dataset[i] for i in range(n)])
    trainer.model.train()
    trl_loss = trainer.compute_loss(trainer.model, trl_batch)
    trl_loss.backward()
    trl_metrics = {k: v[-1] for k, v in trainer._metrics["train"].items()}

    # ours: the same pairs through PreferenceCollator + one concatenated forward + dpo_loss, live reference
    cfg = DPOConfig(output_dir=str(tmp_path / "ours"), beta=beta, loss_type=ours, label_smoothing=eps,
                    sft_weight=sft_weight)
    batch = DPOCollator(PreferenceCollator(tok.pad_token_id, padding_side="right"))(examples)
    policy.train()
    loss, stats, _ = dpo_batch_loss(policy, batch, beta=cfg.beta, loss_type=cfg.loss_type,
                                    label_smoothing=cfg.label_smoothing, reference=reference,
                                    sft_weight=cfg.sft_weight)
    loss.backward()

    assert loss.item() == pytest.approx(trl_loss.item(), abs=1e-5)
    for k in TRL_METRICS:
        assert stats[k] == pytest.approx(trl_metrics[k], abs=1e-5), k
    ours_grads = dict(policy.named_parameters())
    for name, p in trainer.model.named_parameters():
        torch.testing.assert_close(ours_grads[name].grad, p.grad, atol=1e-5, rtol=1e-4, msg=name)


def test_trl_parity_precomputed_reference(tiny, tmp_path):
    """TRL's precompute_ref_log_probs path and ours agree on the stored reference log-probs."""
    from rlhf.commands.dpo import reference_logps

    rows = _pairs(5, seed=6)
    data = _write_jsonl(tmp_path / "pairs.jsonl", rows)
    reference, tok = _load(tiny["model"])
    from datasets import Dataset
    from trl import DPOConfig as TRLDPOConfig
    from trl import DPOTrainer

    args = TRLDPOConfig(output_dir=str(tmp_path / "trl"), per_device_train_batch_size=2, bf16=False,
                        activation_checkpointing=False, report_to=[], use_cpu=True, max_length=64,
                        precompute_ref_log_probs=True, save_strategy="no", disable_tqdm=True)
    trainer = DPOTrainer(model=copy.deepcopy(reference), args=args, train_dataset=Dataset.from_list(rows),
                         processing_class=tok)
    examples, _ = build_preference_dataset(str(data), tok, max_length=64)
    ours = reference_logps(reference, examples, DPOCollator(PreferenceCollator(tok.pad_token_id)), batch_size=3,
                           device="cpu")
    # Sums of ~20 fp32 log-probs near -80 from differently padded batches: equal to fp32 rounding (relative 1e-6).
    for (rc, rr), trl_ex in zip(ours, trainer.train_dataset):
        assert rc == pytest.approx(trl_ex["ref_chosen_logps"], rel=1e-6, abs=1e-5)
        assert rr == pytest.approx(trl_ex["ref_rejected_logps"], rel=1e-6, abs=1e-5)


# ----------------------------------------------------------------------------- log-probs
def test_padding_side_gives_same_logps(tiny):
    model, tok = _load(tiny["model"])
    model = _perturbed(model, seed=1).eval()
    examples, _ = build_preference_dataset(tiny["train"], tok, max_length=64)
    examples = examples[:6]
    out = {}
    for side in ("left", "right"):
        batch = PreferenceCollator(tok.pad_token_id, padding_side=side)(examples)
        with torch.no_grad():
            out[side] = pair_logps(model, batch)
    for k in out["left"]:
        torch.testing.assert_close(out["left"][k], out["right"][k], atol=1e-5, rtol=1e-5, msg=k)
    # and each pair alone (no padding at all) gives the same sums as inside the padded batch
    for i, ex in enumerate(examples[:3]):
        with torch.no_grad():
            alone = pair_logps(model, PreferenceCollator(tok.pad_token_id)([ex]))
        assert alone["chosen_logps"].item() == pytest.approx(out["right"]["chosen_logps"][i].item(), abs=1e-5)
        assert alone["rejected_logps"].item() == pytest.approx(out["right"]["rejected_logps"][i].item(), abs=1e-5)
    # lengths count the response tokens (EOS included), nothing of the prompt
    assert out["right"]["chosen_lengths"].tolist() == [float(len(ex["chosen_ids"])) for ex in examples]


# ----------------------------------------------------------------------------- the stage
def _weights(path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(Path(path) / "model.safetensors"))


def test_smoke_run_checkpoints_models_and_reload(tiny, tmp_path):
    out = tmp_path / "run"
    summary = train_dpo(_cfg(tiny, out))
    rows = read_metrics(out)
    train_rows = [r for r in rows if "train/loss" in r]
    assert [r["step"] for r in train_rows] == [1, 2, 3, 4]
    assert all(math.isfinite(r["train/loss"]) for r in train_rows)
    # step 1's forward is the starting model against itself: ln 2 (sigmoid), as is the step-0 evaluation
    assert train_rows[0]["train/loss"] == pytest.approx(math.log(2), abs=1e-5)
    assert train_rows[0]["rewards/margins"] == pytest.approx(0.0, abs=1e-5)
    eval_rows = [r for r in rows if "eval/loss" in r]
    assert [r["step"] for r in eval_rows] == [0, 2, 4]
    assert eval_rows[0]["eval/loss"] == pytest.approx(math.log(2), abs=1e-5)
    for k in TRL_METRICS:
        assert k in train_rows[-1] and f"eval/{k}" in eval_rows[-1]
    assert eval_rows[-1]["eval/loss"] != pytest.approx(math.log(2), abs=1e-4)

    # checkpoints, intermediate models, summary
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step-0000002", "step-0000004"]
    assert sorted(p.name for p in (out / "models").iterdir()) == ["step-0000002", "step-0000004"]
    assert summary["models"]["0"] == tiny["model"] and set(summary["models"]) == {"0", "2", "4"}
    assert json.loads((out / "summary.json").read_text())["final_eval"] == summary["final_eval"]

    # parameters changed; the final dir equals models/step-4 and the last checkpoint's weights
    start, final = _weights(tiny["model"]), _weights(out)
    assert any(not torch.equal(start[k], final[k]) for k in final)
    step4 = _weights(out / "models" / "step-0000004")
    ckpt = _weights(out / "checkpoints" / "step-0000004")
    for k in final:
        assert torch.equal(final[k], step4[k]), k
        assert torch.equal(final[k], ckpt[k]), k
    assert not any(torch.equal(final[k], _weights(out / "models" / "step-0000002")[k]) for k in final
                   if final[k].dtype.is_floating_point)

    # the saved dir reloads as a plain HF model with the same outputs
    from transformers import AutoModelForCausalLM

    reloaded = AutoModelForCausalLM.from_pretrained(str(out)).eval()
    again, tok = _load(str(out))
    examples, _ = build_preference_dataset(tiny["test"], tok, max_length=64)
    batch = PreferenceCollator(tok.pad_token_id)(examples)
    with torch.no_grad():
        a, b = pair_logps(reloaded, batch), pair_logps(again.eval(), batch)
    torch.testing.assert_close(a["chosen_logps"], b["chosen_logps"], atol=0, rtol=0)

    # training fitted the training pairs: their DPO loss against the starting model fell below ln 2
    start_model, _ = _load(tiny["model"])
    train_examples, _ = build_preference_dataset(tiny["train"], tok, max_length=64)
    with torch.no_grad():
        cfg = _cfg(tiny, out)
        loss, stats, _ = dpo_batch_loss(again.eval(), PreferenceCollator(tok.pad_token_id)(train_examples),
                                        beta=cfg.beta, loss_type=cfg.loss_type, reference=start_model.eval())
    assert loss.item() < math.log(2) and stats["rewards/margins"] > 0


def test_resume_reproduces_the_uninterrupted_run(tiny, tmp_path):
    full = tmp_path / "full"
    train_dpo(_cfg(tiny, full))
    # simulate a run killed after its step-2 checkpoint: drop everything written later
    cut = tmp_path / "cut"
    shutil.copytree(full, cut)
    shutil.rmtree(cut / "checkpoints" / "step-0000004")
    shutil.rmtree(cut / "models" / "step-0000004")
    for f in ("model.safetensors", "summary.json"):
        (cut / f).unlink()
    summary = train_dpo(_cfg(tiny, cut), resume=True)
    assert summary["resumed_from"].endswith("step-0000002")
    a, b = _weights(full), _weights(cut)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-6, msg=k)
    ra = [r for r in read_metrics(full) if "train/loss" in r]
    rb = [r for r in read_metrics(cut) if "train/loss" in r]
    assert [r["step"] for r in rb] == [1, 2, 3, 4]
    for x, y in zip(ra, rb):
        assert x["train/loss"] == pytest.approx(y["train/loss"], abs=1e-6)


@pytest.mark.parametrize("loss_type,eps", [("ipo", 0.0), ("cdpo", 0.1), ("hinge", 0.0)])
def test_live_reference_matches_precomputed(tiny, tmp_path, capsys, loss_type, eps):
    kw = dict(max_steps=3, eval_every=0, save_every=0, save_models=False, loss_type=loss_type, label_smoothing=eps)
    train_dpo(_cfg(tiny, tmp_path / "pre", precompute_ref=True, **kw))
    # 3 steps x 4 pairs end inside the first epoch of 24 pairs: only the 12 pairs drawn are precomputed
    assert "reference log-probs of 12 training and 8 held-out pairs precomputed" in capsys.readouterr().err
    train_dpo(_cfg(tiny, tmp_path / "live", precompute_ref=False, **kw))
    pre, live = read_metrics(tmp_path / "pre"), read_metrics(tmp_path / "live")
    keys = ["train/loss", *TRL_METRICS]
    pre_train, live_train = [r for r in pre if "train/loss" in r], [r for r in live if "train/loss" in r]
    assert len(pre_train) == len(live_train) == 3
    for a, b in zip(pre_train, live_train):
        for k in keys:
            assert a[k] == pytest.approx(b[k], abs=1e-4), k
    assert not (tmp_path / "pre" / "models").exists()


def test_config_checks():
    from rl_core.infra.config import ConfigError

    with pytest.raises(ConfigError, match="label_smoothing"):
        DPOConfig(loss_type="sigmoid", label_smoothing=0.1)
    with pytest.raises(ConfigError, match="label_smoothing"):
        DPOConfig(loss_type="cdpo", label_smoothing=0.5)
    with pytest.raises(ConfigError, match="beta"):
        DPOConfig(beta=0.0)
    with pytest.raises(ConfigError, match="sft_weight"):
        DPOConfig(loss_type="orpo", sft_weight=1.0)
    with pytest.raises(ConfigError, match="sft_weight"):
        DPOConfig(sft_weight=-0.5)
    DPOConfig(loss_type="cdpo", label_smoothing=0.1)
    DPOConfig(loss_type="ipo", sft_weight=0.5)


# ----------------------------------------------------------------------------- the policy as its own reference
def _record_reference(monkeypatch):
    """Patch train_dpo's phases to record the stored reference log-probs and count reference-model loads."""
    import rlhf.commands.dpo as dpo

    seen: dict[str, list] = {"refs": [], "frozen_loads": []}
    original, loader = dpo.precompute_reference, dpo.load_frozen_lm

    def precompute(run, cfg, reference, train_set, eval_set, *rest):
        original(run, cfg, reference, train_set, eval_set, *rest)
        seen["refs"].append([(ex["ref_chosen_logps"], ex["ref_rejected_logps"])
                             for ex in [*train_set, *(eval_set or [])] if "ref_chosen_logps" in ex])

    def frozen(*args, **kwargs):
        seen["frozen_loads"].append(args[0])
        return loader(*args, **kwargs)

    monkeypatch.setattr(dpo, "precompute_reference", precompute)
    monkeypatch.setattr(dpo, "load_frozen_lm", frozen)
    return seen


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_policy_is_its_own_reference(tiny, tmp_path, monkeypatch, precision):
    """precompute_ref with ref_dtype fp32: no reference model is loaded, the policy computes the reference
    log-probs before its first update, and they (and the whole run) equal those of a loaded reference; under
    bf16 autocast too (the pre-pass leaves the policy's forward to be chosen after accelerate's prepare)."""
    import rlhf.commands.dpo as dpo

    seen = _record_reference(monkeypatch)
    own = train_dpo(_cfg(tiny, tmp_path / "own", precision=precision))
    assert seen["frozen_loads"] == [] and own["reference_model_loaded"] is False
    monkeypatch.setattr(dpo, "policy_is_reference", lambda cfg: False)
    loaded = train_dpo(_cfg(tiny, tmp_path / "loaded", precision=precision))
    assert seen["frozen_loads"] == [tiny["model"]] and loaded["reference_model_loaded"] is True
    (a, b) = seen["refs"]
    assert len(a) == len(b) == 4 * 4 + 8  # the 16 training pairs the 4 steps draw, the 8 held-out ones
    torch.testing.assert_close(torch.tensor(a), torch.tensor(b), rtol=0, atol=0)
    ra, rb = read_metrics(tmp_path / "own"), read_metrics(tmp_path / "loaded")
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        for k in ("train/loss", "eval/loss", *TRL_METRICS):
            if k in x:
                assert x[k] == pytest.approx(y[k], abs=1e-6), k
    wa, wb = _weights(tmp_path / "own"), _weights(tmp_path / "loaded")
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)


def test_policy_as_reference_uses_eval_mode_and_restores_training(tiny):
    """The reference pass on a policy in train mode with dropout: dropout off (eval mode) during the pass, the
    same numbers as a frozen copy, and the policy back in train mode after it."""
    from rlhf.commands.dpo import reference_logps
    from rlhf.models import load_frozen_lm

    policy, tok = _load(tiny["model"])
    policy.config.attention_dropout = 0.5  # would change every log-prob if the pass ran in train mode
    for layer in policy.model.layers:
        layer.self_attn.attention_dropout = 0.5
    policy.train()
    frozen = load_frozen_lm(tiny["model"], tok, "fp32", "cpu")
    examples, _ = build_preference_dataset(tiny["train"], tok, max_length=64)
    collate = DPOCollator(PreferenceCollator(tok.pad_token_id))
    own = reference_logps(policy, examples, collate, batch_size=5, device="cpu")
    assert policy.training
    assert own == reference_logps(frozen, examples, collate, batch_size=5, device="cpu")


@pytest.mark.parametrize("ref_dtype,peft,loss_type,expected", [
    ("fp32", False, "sigmoid", True), ("bf16", False, "sigmoid", False), ("fp32", True, "sigmoid", False),
    ("fp32", False, "orpo", False)])
def test_policy_is_reference_conditions(tiny, tmp_path, ref_dtype, peft, loss_type, expected):
    from rlhf.adapters import PeftConfig
    from rlhf.commands.dpo import policy_is_reference

    cfg = _cfg(tiny, tmp_path, ref_dtype=ref_dtype, loss_type=loss_type, peft=PeftConfig(enabled=peft))
    assert policy_is_reference(cfg) is expected
    assert policy_is_reference(_cfg(tiny, tmp_path, precompute_ref=False)) is False


def test_resume_recomputes_reference_from_the_starting_model(tiny, tmp_path, monkeypatch):
    """A resumed run with the policy as its reference stores the reference log-probs of the STARTING model
    (its weights are restored from the checkpoint only after the pass), the same as the uninterrupted run's."""
    seen = _record_reference(monkeypatch)
    full = tmp_path / "full"
    train_dpo(_cfg(tiny, full))
    cut = tmp_path / "cut"
    shutil.copytree(full, cut)
    shutil.rmtree(cut / "checkpoints" / "step-0000004")
    summary = train_dpo(_cfg(tiny, cut), resume=True)
    assert summary["resumed_from"].endswith("step-0000002") and seen["frozen_loads"] == []
    (a, b) = seen["refs"]
    assert a == b


@pytest.mark.parametrize("lora", [False, True])
def test_reference_pre_pass_leaves_the_policy_unplanned(tiny, tmp_path, monkeypatch, lora):
    """The pre-pass (the policy as its own reference, or LoRA's adapter-off policy) runs on a shallow copy, so
    no forward is chosen for the policy object before accelerate's prepare can still change it in place."""
    import rlhf.commands.dpo as dpo
    from rlhf import fast_forward
    from rlhf.adapters import PeftConfig

    seen, prepare, precompute = {}, dpo.prepare_for_training, dpo.precompute_reference

    def prepared(*args, **kwargs):
        seen["policy"] = prepare(*args, **kwargs)
        return seen["policy"]

    def pre_pass(run, cfg, reference, *rest):
        precompute(run, cfg, reference, *rest)
        seen["planned"] = seen["policy"] in fast_forward._plans

    monkeypatch.setattr(dpo, "prepare_for_training", prepared)
    monkeypatch.setattr(dpo, "precompute_reference", pre_pass)
    train_dpo(_cfg(tiny, tmp_path / "run", max_steps=1, eval_data=None, save_models=False,
                   peft=PeftConfig(enabled=lora)))
    assert seen["planned"] is False


# ----------------------------------------------------------------------------- pair_selection: best_vs_worst
def _all_pairs(prompt_id, prompt, responses, beats):
    """Every pair of ``responses`` labelled by ``beats(a, b)`` (True: a preferred), as rlhf preferences writes them."""
    rows = []
    for i in range(len(responses)):
        for j in range(i + 1, len(responses)):
            a, b = responses[i], responses[j]
            c, r = (a, b) if beats(a, b) else (b, a)
            rows.append({"prompt": prompt, "chosen": c, "rejected": r, "prompt_id": prompt_id})
    return rows


def test_best_vs_worst_keeps_the_top_and_bottom_response_of_each_prompt(tmp_path, capsys):
    from rlhf.pairs import load_preference_rows, select_pairs

    order = {" great .": 3, " good .": 2, " fine .": 1, " bad .": 0}
    # prompt 0: a consistent ranking except one upset (fine beats good); shares: great 1, fine 2/3, good 1/3, bad 0
    upset = lambda a, b: (a, b) == (" fine .", " good .") or ((a, b) != (" good .", " fine .") and order[a] > order[b])
    rows = _all_pairs(0, "the film was", list(order), upset)
    # prompt 1 has the SAME text as prompt 0 (a repeated opening) and the reverse ranking: grouped by prompt_id
    rows += _all_pairs(1, "the film was", list(order), lambda a, b: order[a] < order[b])
    # prompt 2: a 3-cycle, every response wins half of its comparisons: no pair
    cyc = [" a .", " b .", " c ."]
    rows += [{"prompt": "p", "chosen": " a .", "rejected": " b .", "prompt_id": 2},
             {"prompt": "p", "chosen": " b .", "rejected": " c .", "prompt_id": 2},
             {"prompt": "p", "chosen": " c .", "rejected": " a .", "prompt_id": 2}]
    rows += [{"prompt": "q", "chosen": " d .", "rejected": " e .", "prompt_id": 3}]  # one pair: kept as it is
    path = _write_jsonl(tmp_path / "pairs.jsonl", rows)
    selected = select_pairs(load_preference_rows(path, keep={"prompt_id": "any"}), "best_vs_worst", verbose=False)
    assert [(p["chosen"], p["rejected"]) for p in selected.pairs] == [(" great .", " bad ."), (" bad .", " great ."),
                                                                    (" d .", " e .")]
    assert all(set(p) == {"prompt", "chosen", "rejected"} for p in selected.pairs)

    # the naive rule on the same rows: win share per (prompt_id, response), argmax over argmin, cycles dropped
    wins, seen = {}, {}
    for r in rows:
        for side, w in (("chosen", 1), ("rejected", 0)):
            k = (r["prompt_id"], r[side])
            wins[k], seen[k] = wins.get(k, 0) + w, seen.get(k, 0) + 1
    naive = []
    for pid in (0, 1, 2, 3):
        share = {resp: wins[(q, resp)] / seen[(q, resp)] for (q, resp) in wins if q == pid}
        if max(share.values()) > min(share.values()):
            naive.append((max(share, key=share.get), min(share, key=share.get)))
    assert naive == [(p["chosen"], p["rejected"]) for p in selected.pairs]

    # without prompt_id the prompt text groups: prompts 0 and 1 merge, great and bad tie at 1/2 and the upset
    # decides (fine 4/6 over good 2/6)
    plain = _write_jsonl(tmp_path / "plain.jsonl", [{k: v for k, v in r.items() if k != "prompt_id"} for r in rows])
    merged = select_pairs(load_preference_rows(plain), "best_vs_worst")
    assert "grouped by the prompt text: the rows have no prompt_id column" in capsys.readouterr().err
    assert [(p["chosen"], p["rejected"]) for p in merged.pairs] == [(" fine .", " good ."), (" d .", " e .")]
    assert select_pairs(load_preference_rows(path), "all", verbose=False).pairs[0]["chosen"] == rows[0]["chosen"]


def test_dpo_trains_on_the_selected_pairs(tiny, tmp_path, capsys):
    from rlhf.tasks.sentiment import gold_score, sample_review

    rng, rows = random.Random(5), []
    for pid in range(8):  # 8 prompts x 3 responses, all 3 pairs each, the more positive one chosen
        prompt = sample_review(rng)[0]
        resps = []
        while len(resps) < 3:
            p2, b = sample_review(rng)
            if " " + b not in resps:
                resps.append(" " + b)
        g = dict(zip(resps, gold_score(resps)))
        rows += _all_pairs(pid, prompt, resps, lambda a, b: (g[a], a) > (g[b], b))
    data = _write_jsonl(tmp_path / "train.jsonl", rows)
    summary = train_dpo(_cfg(tiny, tmp_path / "run", train_data=str(data), pair_selection="best_vs_worst",
                             max_steps=2, eval_every=0, save_every=0))
    assert summary["data"]["train"]["pairs"] == 8 and summary["data"]["train"]["rows_read"] == 24
    err = capsys.readouterr().err
    assert "pair_selection best_vs_worst kept 8 pairs, one per prompt, of 24" in err and "grouped by prompt_id" in err


# ----------------------------------------------------------------------------- the pre-pass over distinct responses
def _all_pairs_rows(n_prompts: int, k: int, seed: int) -> list[dict[str, str]]:
    """All k(k-1)/2 pairs of k completions of each of n_prompts openings (``rlhf preferences --pairing all``)."""
    from rlhf.tasks.sentiment import sample_review

    rng = random.Random(seed)
    by_prompt: dict[str, list[str]] = {}
    while sum(len(v) == k for v in by_prompt.values()) < n_prompts:
        prompt, completion = sample_review(rng)
        found = by_prompt.setdefault(prompt, [])
        if len(found) < k and " " + completion not in found:
            found.append(" " + completion)
    return [{"prompt": p, "chosen": rs[i], "rejected": rs[j]} for p, rs in by_prompt.items() if len(rs) == k
            for i in range(k) for j in range(i + 1, k)]


def test_response_cover_holds_each_distinct_response_once():
    from rlhf.pairs import response_cover

    def ex(p, c, r):
        return {"prompt_ids": list(p), "chosen_ids": list(c), "rejected_ids": list(r), "margin": 1.0}

    # prompt (1,): all 10 pairs of 5 responses; prompt (2,): one pair; prompt (3, 4): a response in two pairs
    five = [(10 + i, 0) for i in range(5)]
    examples = [ex((1,), five[i], five[j]) for i in range(5) for j in range(i + 1, 5)]
    examples += [ex((2,), (7, 0), (8, 0)), ex((3, 4), (5, 0), (6, 0)), ex((3, 4), (9, 0), (5, 0))]
    cover, where = response_cover(examples)
    # ceil(distinct / 2) rows per prompt: 3 + 1 + 2, each distinct (prompt, response) in one of them
    assert len(cover) == 6
    seen = [(tuple(c["prompt_ids"]), tuple(c[side])) for c in cover for side in ("chosen_ids", "rejected_ids")]
    distinct = {(tuple(e["prompt_ids"]), tuple(e[s])) for e in examples for s in ("chosen_ids", "rejected_ids")}
    assert set(seen) == distinct and len(seen) - len(distinct) == 2  # prompt (1,)'s and (3, 4)'s odd ones out
    for e, slots in zip(examples, where):
        for side, (row, at) in zip(("chosen_ids", "rejected_ids"), slots):
            assert cover[row]["prompt_ids"] == e["prompt_ids"]
            assert cover[row][("chosen_ids", "rejected_ids")[at]] == e[side]
    # pairs whose responses recur nowhere cover themselves, in order
    alone = examples[:1] + examples[-3:-1]
    cover, where = response_cover(alone)
    assert cover == [{k: e[k] for k in ("prompt_ids", "chosen_ids", "rejected_ids")} for e in alone]
    assert where == [((i, 0), (i, 1)) for i in range(3)]


def test_reference_pass_runs_each_distinct_response_once(tiny, tmp_path, monkeypatch):
    """All pairs of 4 responses per prompt: the pre-pass gives each pair's log-probs as that pair alone does,
    from a third of the rows (each distinct response once, two to a row)."""
    import rlhf.commands.dpo as dpo

    data = _write_jsonl(tmp_path / "all.jsonl", _all_pairs_rows(3, 4, seed=3))
    model, tok = _load(tiny["model"])
    model = _perturbed(model, seed=2).eval()
    examples, _ = build_preference_dataset(str(data), tok, max_length=64)
    assert len(examples) == 18
    collate = DPOCollator(PreferenceCollator(tok.pad_token_id))
    rows, real = [], dpo.pair_logps
    monkeypatch.setattr(dpo, "pair_logps", lambda m, b: rows.append(b["chosen_input_ids"].shape[0]) or real(m, b))
    ref = dpo.reference_logps(model, examples, collate, batch_size=4, device="cpu")
    assert sum(rows) == 6  # 3 prompts x 4 responses, two to a row (18 pairs, 36 sides)
    monkeypatch.setattr(dpo, "pair_logps", real)
    with torch.no_grad():
        alone = [real(model, collate([e])) for e in examples]
    torch.testing.assert_close(torch.tensor(ref), torch.tensor([[a["chosen_logps"].item(), a["rejected_logps"].item()]
                                                                for a in alone]), atol=1e-5, rtol=1e-5)


def test_grouped_dpo_batch_gives_each_pair_its_own_loss_and_gradients(tiny, tmp_path):
    """Pairs that share responses, collated with each distinct response once: the loss (the mean over the
    pairs), the stats and the gradients equal those of the same pairs one per row, with stored and live
    reference log-probs alike."""
    from rlhf.commands.dpo import reference_logps, train_loss
    from rlhf.pairs import ResponseCoverCollator, response_groups

    data = _write_jsonl(tmp_path / "all.jsonl", _all_pairs_rows(3, 4, seed=4))
    reference, tok = _load(tiny["model"])
    policy = _perturbed(reference, seed=3)
    examples, _ = build_preference_dataset(str(data), tok, max_length=64)
    collate = DPOCollator(PreferenceCollator(tok.pad_token_id))
    for ex, (rc, rr) in zip(examples, reference_logps(reference, examples, collate, batch_size=8, device="cpu")):
        ex["ref_chosen_logps"], ex["ref_rejected_logps"] = rc, rr
    groups = [[examples[i] for i in g] for g in response_groups(examples, 16)]
    grouped = ResponseCoverCollator(collate)(groups)
    flat = collate(examples)
    assert grouped["chosen_input_ids"].shape[0] == 6
    assert torch.equal(grouped["ref_chosen_logps"], flat["ref_chosen_logps"])
    cfg = _cfg(tiny, tmp_path / "unused", beta=0.2, sft_weight=0.5)
    for live in (None, reference):
        out = {}
        for name, batch in (("grouped", grouped), ("flat", flat)):
            policy.zero_grad()
            loss, stats = train_loss(policy, batch, cfg, live)
            loss.backward()
            out[name] = (float(loss.detach()), stats, {n: p.grad.clone() for n, p in policy.named_parameters()})
        assert out["grouped"][0] == pytest.approx(out["flat"][0], rel=1e-5)
        for k in ("rewards/margins", "rewards/accuracies", "logps/chosen"):
            assert out["grouped"][1][k] == pytest.approx(out["flat"][1][k], rel=1e-5, abs=1e-6), k
        for n, g in out["flat"][2].items():
            torch.testing.assert_close(out["grouped"][2][n], g, atol=1e-6, rtol=1e-4, msg=n)


def test_group_responses_in_training(tiny, tmp_path):
    """All pairs of 4 responses per prompt: steps of whole groups, the pre-pass over exactly the drawn pairs
    (a batch beyond it would lack reference log-probs), a live reference too; pairs where no response recurs
    train as without the option, bit for bit."""
    data = _write_jsonl(tmp_path / "all.jsonl", _all_pairs_rows(8, 4, seed=5))
    common = dict(train_data=str(data), eval_data=None, batch_size=10, eval_every=0, save_every=0, save_models=False)
    s = train_dpo(_cfg(tiny, tmp_path / "g", max_steps=3, **common))
    assert s["train_pairs"] == 36 and s["steps"] == 3  # round(10 / 6) = 2 groups of 6 pairs a step
    live = train_dpo(_cfg(tiny, tmp_path / "live", max_steps=3, precompute_ref=False, **common))
    assert live["train_pairs"] == 36 and live["train_loss"] == pytest.approx(s["train_loss"], rel=1e-4)
    a = train_dpo(_cfg(tiny, tmp_path / "on", max_steps=3, eval_every=0, save_every=0, save_models=False))
    b = train_dpo(_cfg(tiny, tmp_path / "off", max_steps=3, eval_every=0, save_every=0, save_models=False,
                       group_responses=False))
    assert a["train_loss"] == b["train_loss"] and a["train_pairs"] == b["train_pairs"] == 12


def test_group_responses_resume_reproduces_the_uninterrupted_run(tiny, tmp_path):
    """Grouped pairs, killed after the step-2 checkpoint inside the first epoch: the resumed run precomputes the
    same drawn prefix of groups and ends where the uninterrupted run does."""
    data = _write_jsonl(tmp_path / "all.jsonl", _all_pairs_rows(8, 4, seed=6))
    kw = dict(train_data=str(data), eval_data=None, batch_size=12, max_steps=4, save_every=2, eval_every=0,
              save_models=False)
    full, cut = tmp_path / "full", tmp_path / "cut"
    train_dpo(_cfg(tiny, full, **kw))
    shutil.copytree(full, cut)
    shutil.rmtree(cut / "checkpoints" / "step-0000004")
    (cut / "model.safetensors").unlink()
    assert train_dpo(_cfg(tiny, cut, **kw), resume=True)["resumed_from"].endswith("step-0000002")
    a, b = _weights(full), _weights(cut)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-6, msg=k)


def test_held_out_pairs_that_share_responses_evaluate_from_each_once(tiny, tmp_path, monkeypatch):
    """Held-out pairs of 4 responses per prompt: the evaluation runs each batch's distinct responses once and gives
    the metrics of the pairs one per row."""
    import rlhf.commands.dpo as dpo

    data = _write_jsonl(tmp_path / "all.jsonl", _all_pairs_rows(4, 4, seed=7))
    kw = dict(eval_data=str(data), max_steps=2, eval_every=0, save_every=0, save_models=False, eval_batch_size=8)
    rows, real = [], dpo.pair_logps
    monkeypatch.setattr(dpo, "pair_logps", lambda m, b: rows.append(b["chosen_input_ids"].shape[0]) or real(m, b))
    covered = train_dpo(_cfg(tiny, tmp_path / "covered", **kw))
    n_cover = sum(rows)
    monkeypatch.setattr(dpo, "response_cover", lambda ex: (list(ex), [((i, 0), (i, 1)) for i in range(len(ex))]))
    rows.clear()
    plain = train_dpo(_cfg(tiny, tmp_path / "plain", **kw))
    assert n_cover < sum(rows)
    for k, v in plain["final_eval"].items():
        assert covered["final_eval"][k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
