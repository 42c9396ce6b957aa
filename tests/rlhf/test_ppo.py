"""rlhf ppo (and rloo, grpo, reinforce) on tiny models: reward shaping on real rollouts, the core is the one
doing the math, smoke runs of every algorithm, and resume == uninterrupted."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

ALGOS = ["ppo", "rloo", "grpo", "reinforce"]
RM_MARKER = "tiny_reward_model"


# ----------------------------------------------------------------------------- the tiny world
def build_ppo_world(root: Path, tokenizer: Any, tiny_model_dir: Path, sft_files: dict[str, Path]) -> dict[str, Path]:
    """A policy that has learned to stop (40 quick SFT steps from the conftest's random tiny Llama), a tiny
    random reward model (sequence classification, num_labels=1) and train/test prompt files."""
    from transformers import AutoModelForSequenceClassification

    from rl_core.masked import masked_mean
    from rlhf.data import LMCollator, build_lm_dataset
    from rlhf.models import load_causal_lm, save_model
    from rlhf.sequence import sequence_logprobs

    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    lm = load_causal_lm(str(tiny_model_dir), tokenizer)
    examples, _ = build_lm_dataset(sft_files["train"], tokenizer, max_length=48)
    collate = LMCollator(tokenizer.pad_token_id)
    opt = torch.optim.Adam(lm.parameters(), lr=1e-2)
    for i in range(40):
        batch = collate([examples[(i * 16 + j) % len(examples)] for j in range(16)])
        logprobs, mask = sequence_logprobs(lm, batch["input_ids"], batch["attention_mask"], batch["response_mask"])
        loss = -masked_mean(logprobs, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    save_model(lm, tokenizer, root / "sft")

    rm_config = type(lm.config)(**{**lm.config.to_dict(), "num_labels": 1, "id2label": {0: "LABEL_0"},
                                    "label2id": {"LABEL_0": 0}, "architectures": None})
    torch.manual_seed(1)
    rm = AutoModelForSequenceClassification.from_config(rm_config)
    rm.config.pad_token_id = tokenizer.pad_token_id
    save_model(rm, tokenizer, root / RM_MARKER)

    prompts = [json.loads(line)["prompt"] for line in sft_files["train"].read_text().splitlines()]
    (root / "train_prompts.jsonl").write_text("".join(json.dumps({"prompt": p}) + "\n" for p in prompts[:32]))
    (root / "test_prompts.jsonl").write_text("".join(json.dumps({"prompt": p}) + "\n" for p in prompts[32:40]))
    return {"sft": root / "sft", "rm": root / RM_MARKER, "train": root / "train_prompts.jsonl",
            "test": root / "test_prompts.jsonl"}


def tiny_ppo_kwargs(world: dict[str, Path], algo: str, out: Path, **over: Any) -> dict[str, Any]:
    kw = dict(output_dir=str(out), model=str(world["sft"]), reward_model=str(world["rm"]),
              train_prompts=str(world["train"]), test_prompts=str(world["test"]), algo=algo, batch_size=4,
              num_samples_per_prompt=2 if algo in ("rloo", "grpo") else 1, max_steps=2, max_new_tokens=6,
              minibatch_size=4, ppo_epochs=1 if algo == "reinforce" else 2, lr=1e-3, eval_every=1, save_every=1,
              gold_judge="rlhf.tasks.sentiment:gold_judge", grammar_check="rlhf.tasks.sentiment:grammatical_fraction",
              tensorboard=False, eval_batch_size=8, missing_eos_penalty=0.5)
    kw.update(over)
    return kw


@pytest.fixture(scope="module")
def world(tmp_path_factory, tokenizer, tiny_model_dir, sft_files):
    return build_ppo_world(tmp_path_factory.mktemp("ppo_world"), tokenizer, tiny_model_dir, sft_files)


def _weights(d: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(d / "model.safetensors"))


class Spy:
    """Wraps a module attribute, recording each call's arguments and result."""

    def __init__(self, monkeypatch, module: Any, name: str):
        self.calls: list[tuple[tuple, dict, Any]] = []
        original = getattr(module, name)

        def wrapper(*args, **kwargs):
            result = original(*args, **kwargs)
            self.calls.append((args, kwargs, result))
            return result

        monkeypatch.setattr(module, name, wrapper)


@pytest.fixture(scope="module")
def runs(world, tmp_path_factory):
    """One 2-step run of every algorithm (plus ppo with a value head), with the core functions spied on."""
    import rlhf.commands.ppo as ppo_module
    import rlhf.sampling
    from rlhf.commands.ppo import PPOConfig, train_ppo

    out: dict[str, dict[str, Any]] = {}
    root = tmp_path_factory.mktemp("ppo_runs")
    for name, algo, over in [(a, a, {}) for a in ALGOS] + [("ppo_value_head", "ppo", {"critic": "value_head"})]:
        mp = pytest.MonkeyPatch()
        # the core functions as the stage module imported them (from rl_core), and the one sampler
        spies = {n: Spy(mp, mod, n) for mod, n in [
            (ppo_module, "gae"), (ppo_module, "ppo_update"), (ppo_module, "kl_shaped_rewards"),
            (ppo_module, "leave_one_out_advantages"), (ppo_module, "group_advantages"),
            (ppo_module, "reward_to_go"), (rlhf.sampling, "sample")]}
        try:
            cfg = PPOConfig(**tiny_ppo_kwargs(world, algo, root / name, **over))
            summary = train_ppo(cfg)
        finally:
            mp.undo()
        out[name] = {"cfg": cfg, "summary": summary, "spies": spies, "dir": root / name}
    return out


# ----------------------------------------------------------------------------- reward shaping on a real rollout
def test_shaped_rewards_kl_on_every_token_score_on_last_nothing_after_eos(runs, world, tokenizer):
    from rlhf.reward_model import RewardModel
    from rlhf.rollout import decode_responses

    r = runs["ppo"]
    rm = RewardModel.from_pretrained(str(world["rm"]))
    spies = r["spies"]
    rollout_calls = [c for c in spies["sample"].calls if c[0][1].shape[0] == r["cfg"].rollout_prompts]
    assert len(spies["kl_shaped_rewards"].calls) == 2 == len(rollout_calls)
    eos = 1  # the task tokenizer's <eos>
    saw_eos = saw_no_eos = False
    for (args, kwargs, (rewards, stats)), (_, _, rollout) in zip(spies["kl_shaped_rewards"].calls, rollout_calls):
        scores, logprobs, ref_logprobs, mask, kl_coef, kind = args
        assert kind == "k1" and kl_coef == r["cfg"].kl_coef
        assert torch.equal(mask, rollout.token_mask) and torch.equal(logprobs, rollout.logprobs)
        resp = rollout.response_ids
        for b in range(resp.shape[0]):
            ids = resp[b].tolist()
            end = ids.index(eos) if eos in ids else len(ids) - 1  # the last response token
            saw_eos |= eos in ids
            saw_no_eos |= eos not in ids
            kl = logprobs[b] - ref_logprobs[b]
            for t in range(len(ids)):
                if t < end:
                    assert rewards[b, t].item() == pytest.approx(-kl_coef * kl[t].item(), abs=1e-6)
                elif t == end:
                    assert rewards[b, t].item() == pytest.approx(scores[b].item() - kl_coef * kl[t].item(), abs=1e-6)
                else:
                    assert rewards[b, t].item() == 0.0 and mask[b, t] == 0  # nothing after EOS
        # the score is the reward model's on the decoded pair, minus missing_eos_penalty for rows that never ended
        P = rollout.prompt_length
        prompts = [tokenizer.decode(row[m.bool()]) for row, m in zip(rollout.input_ids[:, :P], rollout.attention_mask[:, :P])]
        expected = torch.tensor(rm.score(prompts, decode_responses(tokenizer, rollout)))
        expected -= r["cfg"].missing_eos_penalty * (~rollout.ended_with_eos(eos)).float()
        torch.testing.assert_close(scores.float(), expected, atol=1e-5, rtol=1e-5)
        assert stats["kl"] == pytest.approx(float(((logprobs - ref_logprobs) * mask).sum(-1).mean()), abs=1e-5)
    assert saw_eos and saw_no_eos, "the tiny SFT model should end some responses with EOS and not others"


def test_lm_path_uses_the_core_gae_and_ppo_update(runs):
    r = runs["ppo"]
    spies = r["spies"]
    assert len(spies["gae"].calls) == 2 and len(spies["ppo_update"].calls) == 2
    for (g_args, g_kwargs, (adv, ret)), (p_args, p_kwargs, _) in zip(spies["gae"].calls, spies["ppo_update"].calls):
        rewards, values, next_values, terminated, done, gamma, lam, mask = g_args
        assert (gamma, lam) == (1.0, 0.95)
        assert torch.equal(terminated, done) and (terminated.sum(-1) == 1).all()  # one terminal token per row
        assert torch.equal(next_values[:, :-1], values[:, 1:])
        batch = p_args[1]
        assert torch.equal(batch["returns"], ret) and torch.equal(batch["mask"], mask)
        a = batch["advantages"][mask.bool()]
        assert abs(a.mean().item()) < 1e-5 and a.std().item() == pytest.approx(1.0, abs=1e-3)  # whitened (masked)
        assert (batch["advantages"][~mask.bool()] == 0).all()
        assert p_kwargs["loss_kind"] == "clip" and p_kwargs["n_epochs"] == 2
    assert not runs["rloo"]["spies"]["gae"].calls and len(runs["rloo"]["spies"]["leave_one_out_advantages"].calls) == 2
    assert len(runs["grpo"]["spies"]["group_advantages"].calls) == 2
    grpo_kwargs = runs["grpo"]["spies"]["ppo_update"].calls[0][1]
    assert grpo_kwargs["ref_kl_coef"] == runs["grpo"]["cfg"].kl_coef  # TRL's convention: k3 KL in the loss
    assert "ref_logprobs" in runs["grpo"]["spies"]["ppo_update"].calls[0][0][1]
    assert len(runs["reinforce"]["spies"]["reward_to_go"].calls) == 2
    assert runs["reinforce"]["spies"]["ppo_update"].calls[0][1]["loss_kind"] == "pg"


def test_rlhf_package_defines_no_second_copy_of_the_core_math():
    root = Path(__file__).resolve().parents[2] / "rlhf"
    core = ["gae", "masked_mean", "masked_whiten", "masked_var", "kl_estimate", "kl_shaped_rewards",
            "ppo_clip_loss", "policy_gradient_loss", "value_loss", "ppo_update", "reward_to_go",
            "group_advantages", "leave_one_out_advantages", "whiten"]
    pattern = re.compile(r"^\s*def (" + "|".join(core) + r")\s*\(", re.M)
    offenders = [f"{p.relative_to(root)}: def {m}" for p in root.rglob("*.py") for m in pattern.findall(p.read_text())]
    assert not offenders, offenders


# ----------------------------------------------------------------------------- every algorithm runs
@pytest.mark.parametrize("name", ALGOS + ["ppo_value_head"])
def test_smoke_finite_params_changed_checkpoint_written(runs, world, name):
    import math

    r = runs[name]
    out: Path = r["dir"]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    train = [row for row in rows if "loss/policy" in row]
    assert [row["step"] for row in train] == [1, 2]
    for row in train:
        for key in ("objective/kl", "objective/scores", "objective/rlhf_reward", "objective/non_score_reward",
                    "objective/entropy", "policy/approxkl", "policy/clipfrac", "policy/entropy", "loss/policy",
                    "val/ratio", "val/num_eos_tokens"):
            assert math.isfinite(row[key]), (key, row[key])
    if r["cfg"].algo == "ppo":  # only a critic has a value loss
        assert all(row["loss/value"] > 0 and math.isfinite(row["val/explained_variance"]) for row in train)
    else:
        assert all("loss/value" not in row for row in train)
    evals = [row for row in rows if "eval/gold_score" in row]
    assert [row["step"] for row in evals] == [0, 1, 2]
    assert evals[0]["eval/kl"] == pytest.approx(0.0, abs=1e-4)  # step 0 is the SFT model itself
    before, after = _weights(world["sft"]), _weights(out)
    assert any(not torch.equal(before[k], after[k]) for k in after), "the policy did not change"
    assert (out / "checkpoints" / "step-0000002" / "trainer_state.json").is_file()
    assert (out / "models" / "step-0000001" / "config.json").is_file()
    assert (out / "eval" / "step-0000002.jsonl").is_file()
    s = r["summary"]
    assert s["steps"] == 2 and [p["step"] for p in s["eval_curve"]] == [0, 1, 2]
    assert (out / "critic" / "config.json").is_file() == (name == "ppo")


# ----------------------------------------------------------------------------- resume
def test_resume_equals_uninterrupted_run(world, tmp_path):
    from rlhf.commands.ppo import PPOConfig, train_ppo

    kw = dict(max_steps=3, save_every=1, keep_checkpoints=5, eval_every=0, test_prompts=None)
    full = tmp_path / "full"
    train_ppo(PPOConfig(**tiny_ppo_kwargs(world, "ppo", full, **kw)))
    # "Kill" a copy of the run after step 2: drop everything written later (step-3 checkpoint, final model).
    cut = tmp_path / "cut"
    shutil.copytree(full, cut)
    shutil.rmtree(cut / "checkpoints" / "step-0000003")
    for f in ("model.safetensors", "summary.json"):
        (cut / f).unlink()
    train_ppo(PPOConfig(**tiny_ppo_kwargs(world, "ppo", cut, **kw)), resume=True)
    a, b = _weights(full), _weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    drop = {"train/tokens_per_second", "time/rollout_s", "time/step_s", "time/step_cpu_s"}
    rows = [[{k: v for k, v in json.loads(line).items() if k not in drop}
             for line in (d / "metrics.jsonl").read_text().splitlines()] for d in (full, cut)]
    assert rows[0] == rows[1]
    assert json.loads((cut / "summary.json").read_text())["resumed_from"].endswith("step-0000002")


@pytest.mark.parametrize("arch", ["llama", "gpt2"])
def test_response_only_forward_equals_the_full_forwards_slices(tokenizer, arch):
    """PolicyAndCritic(prompt_length=P), the update's forward, and response_logits, the reference's, compute the
    LM head, the critic's score head and (lean path) the last layer at the response positions P-1.. only: their
    logits and values equal the full forward's slices there, gradients included, for a Llama (the lean forward)
    and GPT-2 (HF's, with logits_to_keep), with a reward-model critic and with a value head on the policy; the
    LoRA reference (adapter off) likewise."""
    import peft
    from transformers import AutoModelForSequenceClassification

    from rlhf.adapters import AdapterDisabled
    from rlhf.commands.ppo import PolicyAndCritic, ValueModel
    from rlhf.models import build_tiny_lm
    from rlhf.sequence import forward_logits, response_logits

    policy = build_tiny_lm(tokenizer, arch, seed=0, hidden_size=32, num_layers=2, num_heads=4)
    cfg = type(policy.config)(**{**policy.config.to_dict(), "num_labels": 1, "architectures": None})
    torch.manual_seed(1)
    rm = AutoModelForSequenceClassification.from_config(cfg)
    rm.config.pad_token_id = tokenizer.pad_token_id
    g = torch.Generator().manual_seed(0)
    B, P, L = 4, 6, 5
    ids = torch.randint(5, len(tokenizer), (B, P + L), generator=g)
    mask = torch.ones_like(ids)
    mask[0, :2] = 0  # left padding
    mask[1, :1] = 0
    mask[2, P + 3:] = 0  # a response that ended early
    ids = ids.masked_fill(mask == 0, tokenizer.pad_token_id)
    real = mask[:, P - 1:].bool()
    for trained in (PolicyAndCritic(policy, ValueModel(rm)), PolicyAndCritic(policy, value_head=True)):
        outs = []
        for prompt_length in (None, P):
            trained.zero_grad(set_to_none=True)
            logits, values = trained(ids, mask, prompt_length=prompt_length)
            if prompt_length is None:
                logits, values = logits[:, P - 1:], values[:, P - 1:]
            # the real positions only: at padding the two forwards differ by design (what a padding query
            # attends to), and the update masks those positions out
            logits, values = logits[real], values[real]
            (logits.square().mean() + values.square().mean()).backward()
            grads = [p.grad.clone() for p in trained.parameters() if p.grad is not None]
            outs.append((logits.detach(), values.detach(), grads))
        (full_l, full_v, full_g), (resp_l, resp_v, resp_g) = outs
        assert resp_l.shape == (int(real.sum()), policy.config.vocab_size)
        torch.testing.assert_close(resp_l, full_l, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(resp_v, full_v, rtol=1e-4, atol=1e-5)
        assert len(resp_g) == len(full_g)
        for a, b in zip(resp_g, full_g):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    lora = peft.get_peft_model(policy, peft.LoraConfig(r=4, target_modules="all-linear"))
    ref = AdapterDisabled(lora)
    with torch.no_grad():
        torch.testing.assert_close(response_logits(ref, ids, mask, P)[real],
                                   forward_logits(ref, ids, mask)[:, P - 1:][real], rtol=1e-4, atol=1e-5)
