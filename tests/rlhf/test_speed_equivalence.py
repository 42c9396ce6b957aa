"""The speed paths compute what the plain paths compute: same log-probs, rewards, losses and gradients.

Each optimisation of the training steps is checked against a naive computation written here, independently of
the library: full logits of each sequence on its own, ``log_softmax`` and a gather, the sequence-classification
model's own pooled score. Covered: log-probs from the LM head at the target positions only
(:func:`rlhf.sequence.sequence_logprobs`), one forward per preference pair with the prompt shared by both
responses (:func:`rlhf.commands.dpo.pair_logps` for DPO, :func:`rlhf.commands.reward.pair_rewards` for reward
models), and the fused AdamW step of :meth:`rlhf.engine.Run.optimizer`. The real-architecture models
are the tiny random ones of ``tests/rlhf/tiny_models.py`` (GPT-2, Llama, Qwen2, Gemma, GPT-NeoX, Phi, Mistral).
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest
import torch

from rlhf.models import load_causal_lm, load_reward_model, load_tokenizer
from rlhf.pairs import PreferenceCollator, build_preference_dataset
from rlhf.commands.dpo import pair_logps
from rlhf.sequence import label_logprobs, sequence_logprobs, shared_prompt_layout

from .tiny_models import ARCHS, build_model, build_tokenizers, datasets_for

ARCH_NAMES = ["gpt2", "llama", "qwen2", "gemma", "gpt_neox", "phi", "mistral"]
TOL = dict(rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("speed")
    toks = build_tokenizers(root)
    models = {a: build_model(a, toks[ARCHS[a].tokenizer], root / a).path for a in ARCH_NAMES}
    return {"models": models, "data": datasets_for(root / "data", n=12)}


def _pairs(model_dir: Path, data: dict, n: int = 6) -> tuple[object, list[dict]]:
    tok = load_tokenizer(str(model_dir), padding_side="right")
    examples, _ = build_preference_dataset(str(data["prefs"]), tok, max_length=60, verbose=False)
    return tok, examples[:n]


def _grads(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])


def _naive_summed(model, ids: list[int], n_prompt: int) -> torch.Tensor:
    """log p(response | prompt) of ONE unpadded sequence: full logits, log_softmax, gather (the definition)."""
    x = torch.tensor([ids])
    logp = torch.log_softmax(model(input_ids=x).logits[0, :-1].float(), dim=-1)
    targets = torch.arange(n_prompt - 1, len(ids) - 1)
    return logp[targets, x[0, n_prompt:]].sum()


def test_label_logprobs_is_log_softmax_gather():
    logits, labels = torch.randn(3, 5, 11), torch.randint(0, 11, (3, 5))
    naive = torch.stack([torch.stack([torch.log_softmax(logits[b, t], -1)[labels[b, t]] for t in range(5)])
                         for b in range(3)])
    torch.testing.assert_close(label_logprobs(logits, labels), naive)


@pytest.mark.parametrize("arch", ARCH_NAMES)
def test_sequence_logprobs_head_at_targets_only_equals_full_logits(world, arch):
    """LM head at the target positions only: the masked log-probs and their gradients are the full path's."""
    model_dir = world["models"][arch]
    tok, examples = _pairs(model_dir, world["data"])
    model = load_causal_lm(str(model_dir), tok).train()
    seqs = [(e["prompt_ids"] + e["chosen_ids"], len(e["prompt_ids"])) for e in examples]
    width = max(len(s) for s, _ in seqs)
    ids = torch.full((len(seqs), width), tok.pad_token_id)
    attn, resp = torch.zeros_like(ids), torch.zeros_like(ids)
    for i, (s, p) in enumerate(seqs):
        ids[i, :len(s)], attn[i, :len(s)], resp[i, p:len(s)] = torch.tensor(s), 1, 1
    logprobs, mask = sequence_logprobs(model, ids, attn, resp)
    ours = (logprobs * mask).sum(-1)
    ours.sum().backward()
    g_ours = _grads(model)
    model.zero_grad()
    naive = torch.stack([_naive_summed(model, s, p) for s, p in seqs])
    naive.sum().backward()
    torch.testing.assert_close(ours, naive, **TOL)
    torch.testing.assert_close(g_ours, _grads(model), **TOL)


def test_shared_prompt_layout_against_a_naive_loop():
    """Row = prompt | chosen | rejected; rejected positions restart after the prompt; the first rejected token is
    predicted from the last prompt token; attention never crosses from rejected to chosen."""
    rng = random.Random(0)
    examples = [{"prompt_ids": [rng.randrange(3, 50) for _ in range(rng.randint(1, 4))],
                 "chosen_ids": [rng.randrange(3, 50) for _ in range(rng.randint(1, 5))],
                 "rejected_ids": [rng.randrange(3, 50) for _ in range(rng.randint(1, 5))]} for _ in range(5)]
    for side in ("right", "left"):
        layout = shared_prompt_layout(PreferenceCollator(0, padding_side=side)(examples))
        mask = layout["attention_mask"][:, 0]
        for b, e in enumerate(examples):
            p, c, r = e["prompt_ids"], e["chosen_ids"], e["rejected_ids"]
            n = len(p) + len(c) + len(r)
            assert layout["input_ids"][b, :n].tolist() == p + c + r
            pos = list(range(len(p) + len(c))) + list(range(len(p), len(p) + len(r)))
            assert layout["position_ids"][b, :n].tolist() == pos
            seg = [0] * len(p) + [1] * len(c) + [2] * len(r)
            assert layout["segment_ids"][b].tolist() == seg + [-1] * (mask.shape[-1] - n)
            for q in range(n):
                for k in range(n):
                    allowed = k <= q and (seg[k] == 0 or seg[k] == seg[q])
                    assert bool(mask[b, q, k]) == allowed, (b, q, k)
                if seg[q] > 0:
                    src = len(p) - 1 if q == len(p) + len(c) else q - 1
                    assert int(layout["source_index"][b, q]) == src
            assert int(layout["chosen_last"][b]) == len(p) + len(c) - 1
            assert int(layout["rejected_last"][b]) == n - 1


@pytest.mark.parametrize("arch", ARCH_NAMES)
@pytest.mark.parametrize("side", ["right", "left"])
def test_shared_prompt_pair_logprobs_equal_two_separate_forwards(world, arch, side):
    """DPO's pair log-probs with one prompt forward per pair: the values and gradients of separate forwards."""
    model_dir = world["models"][arch]
    tok, examples = _pairs(model_dir, world["data"])
    model = load_causal_lm(str(model_dir), tok).train()
    lp = pair_logps(model, PreferenceCollator(tok.pad_token_id, padding_side=side)(examples))
    chosen, rejected = lp["chosen_logps"], lp["rejected_logps"]
    (chosen.sum() - 2 * rejected.sum()).backward()
    g_ours = _grads(model)
    model.zero_grad()
    n_c = torch.stack([_naive_summed(model, e["prompt_ids"] + e["chosen_ids"], len(e["prompt_ids"])) for e in examples])
    n_r = torch.stack([_naive_summed(model, e["prompt_ids"] + e["rejected_ids"], len(e["prompt_ids"]))
                       for e in examples])
    (n_c.sum() - 2 * n_r.sum()).backward()
    torch.testing.assert_close(chosen, n_c, **TOL)
    torch.testing.assert_close(rejected, n_r, **TOL)
    torch.testing.assert_close(g_ours, _grads(model), **TOL)


def test_pairs_with_different_prompts_fall_back_to_the_plain_forward(world):
    model_dir = world["models"]["llama"]
    tok, examples = _pairs(model_dir, world["data"], n=2)
    model = load_causal_lm(str(model_dir), tok)
    batch = PreferenceCollator(tok.pad_token_id)(examples)
    batch["rejected_input_ids"][0, 0] = (batch["rejected_input_ids"][0, 0] + 1) % len(tok)  # prompts now differ
    assert shared_prompt_layout(batch) is None
    lp = pair_logps(model, batch)
    chosen, rejected = lp["chosen_logps"], lp["rejected_logps"]
    e = examples[0]
    other = batch["rejected_input_ids"][0, :len(e["prompt_ids"]) + len(e["rejected_ids"])].tolist()
    with torch.no_grad():
        torch.testing.assert_close(rejected[0], _naive_summed(model, other, len(e["prompt_ids"])), **TOL)
        torch.testing.assert_close(chosen[0], _naive_summed(model, e["prompt_ids"] + e["chosen_ids"],
                                                            len(e["prompt_ids"])), **TOL)


def test_eager_attention_takes_the_plain_path_with_the_same_numbers(world):
    model_dir = world["models"]["llama"]
    tok, examples = _pairs(model_dir, world["data"])
    batch = PreferenceCollator(tok.pad_token_id)(examples)
    sdpa = load_causal_lm(str(model_dir), tok)
    eager = load_causal_lm(str(model_dir), tok)
    eager.config._attn_implementation = "eager"
    with torch.no_grad():
        a, b = pair_logps(sdpa, batch), pair_logps(eager, batch)
        for key in ("chosen_logps", "rejected_logps"):
            torch.testing.assert_close(a[key], b[key], **TOL)


def test_pairs_are_batched_by_the_width_of_the_layout_the_forward_runs(world, monkeypatch):
    """Batching by length groups pairs by their width in the layout the forward runs: prompt + chosen + rejected
    in the one-row layout (SDPA), prompt + the longer response in two rows (eager attention). The training order
    of dpo and reward and the reference pre-pass's batches follow it."""
    from rlhf.commands import dpo, reward
    from rlhf.engine import Run
    from rlhf.pairs import pair_widths

    model_dir = world["models"]["llama"]
    tok, examples = _pairs(model_dir, world["data"], n=12)
    one_row = [len(e["prompt_ids"]) + len(e["chosen_ids"]) + len(e["rejected_ids"]) for e in examples]
    two_rows = [len(e["prompt_ids"]) + max(len(e["chosen_ids"]), len(e["rejected_ids"])) for e in examples]
    assert one_row != two_rows
    policy, scorer = load_causal_lm(str(model_dir), tok), load_reward_model(str(model_dir), tok)
    for runs, model in ((dpo.runs_shared_prompt, policy), (reward.runs_shared_prompt, scorer)):
        assert pair_widths(examples, lambda w, m=model, r=runs: r(m, w)) == one_row
        model.config._attn_implementation = "eager"
        assert pair_widths(examples, lambda w, m=model, r=runs: r(m, w)) == two_rows
        model.config._attn_implementation = "sdpa"
    assert pair_widths([], lambda w: True) == []

    # the reference pre-pass: batches in one-row width order, results in the order given
    seen: list[list[int]] = []
    real = dpo.pair_logps

    def spy(model, batch):
        seen.append((batch["chosen_attention_mask"].sum(-1) + batch["rejected_attention_mask"].sum(-1)
                     - (batch["chosen_attention_mask"] * (1 - batch["chosen_response_mask"])).sum(-1)).tolist())
        return real(model, batch)

    monkeypatch.setattr(dpo, "pair_logps", spy)
    collate = dpo.DPOCollator(PreferenceCollator(tok.pad_token_id))
    ref = dpo.reference_logps(policy, examples, collate, batch_size=4, device="cpu")
    assert [w for b in seen for w in b] == sorted(one_row)
    monkeypatch.setattr(dpo, "pair_logps", real)
    with torch.no_grad():
        alone = [dpo.pair_logps(policy, collate([e])) for e in examples]
    torch.testing.assert_close(torch.tensor(ref), torch.tensor([[a["chosen_logps"].item(), a["rejected_logps"].item()]
                                                                for a in alone]), **TOL)

    # the training dataloaders are grouped by the one-row widths
    captured: dict[str, list[int]] = {}
    real_loader = Run.dataloader

    def loader(self, dataset, collate, *args, lengths=None, **kw):
        if lengths is not None:
            captured[self.cfg.__class__.__name__] = list(lengths)
        return real_loader(self, dataset, collate, *args, lengths=lengths, **kw)

    monkeypatch.setattr(Run, "dataloader", loader)
    out = Path(world["data"]["prefs"]).parent.parent
    common = dict(model=str(model_dir), train_data=str(world["data"]["prefs"]), eval_data=None, batch_size=4,
                  max_steps=1, max_length=60, save_every=0, save_models=False, tensorboard=False)
    dpo.train_dpo(dpo.DPOConfig(output_dir=str(out / "w_dpo"), **common))
    reward.train_reward(reward.RewardConfig(output_dir=str(out / "w_rm"), **{k: v for k, v in common.items()
                                                                             if k != "save_models"}))
    full, _ = build_preference_dataset(str(world["data"]["prefs"]), tok, max_length=60, verbose=False)
    expected = [len(e["prompt_ids"]) + len(e["chosen_ids"]) + len(e["rejected_ids"]) for e in full]
    assert captured == {"DPOConfig": expected, "RewardConfig": expected}


@pytest.mark.parametrize("arch", ["llama", "gpt2", "qwen2"])
def test_shared_prompt_rewards_equal_the_pooled_score_of_each_sequence(world, arch):
    """Reward pairs with the prompt shared: the score head read at each response's last token equals the
    sequence-classification model's own (pooled) score of each sequence alone, gradients included."""
    from rlhf.commands.reward import pair_rewards

    model_dir = world["models"][arch]
    tok, examples = _pairs(model_dir, world["data"])
    model = load_reward_model(str(model_dir), tok).train()
    chosen, rejected = pair_rewards(model, PreferenceCollator(tok.pad_token_id)(examples))
    (chosen - rejected).sum().backward()
    g_ours = _grads(model)
    model.zero_grad()

    def alone(ids: list[int]) -> torch.Tensor:
        return model(input_ids=torch.tensor([ids])).logits[0, 0].float()

    n_c = torch.stack([alone(e["prompt_ids"] + e["chosen_ids"]) for e in examples])
    n_r = torch.stack([alone(e["prompt_ids"] + e["rejected_ids"]) for e in examples])
    (n_c - n_r).sum().backward()
    torch.testing.assert_close(chosen, n_c, **TOL)
    torch.testing.assert_close(rejected, n_r, **TOL)
    torch.testing.assert_close(g_ours, _grads(model), **TOL)


def test_engine_adamw_step_equals_the_reference_adamw(tmp_path):
    """The engine's (fused) AdamW moves the parameters as torch's default AdamW does."""
    from rlhf.commands.sft import SFTConfig
    from rlhf.engine import start_run

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.LayerNorm(5), torch.nn.Linear(5, 3))
    ref = torch.nn.Sequential(torch.nn.Linear(7, 5), torch.nn.LayerNorm(5), torch.nn.Linear(5, 3))
    ref.load_state_dict(net.state_dict())
    run = start_run(SFTConfig(output_dir=str(tmp_path / "run"), tensorboard=False, weight_decay=0.1, lr=1e-2),
                    stage="sft")
    ours = run.optimizer(net)
    decay = [p for p in ref.parameters() if p.ndim >= 2]
    plain = torch.optim.AdamW([{"params": decay, "weight_decay": 0.1},
                               {"params": [p for p in ref.parameters() if p.ndim < 2], "weight_decay": 0.0}],
                              lr=1e-2, foreach=False, fused=False)
    for step in range(3):
        x = torch.randn(4, 7, generator=torch.Generator().manual_seed(step))
        for m, opt in ((net, ours), (ref, plain)):
            opt.zero_grad()
            m(x).pow(2).sum().backward()
            opt.step()
    for a, b in zip(net.parameters(), ref.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
