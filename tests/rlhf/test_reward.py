"""Tier (b): `train_reward` for a few steps on a tiny model: finite loss, parameters changed, checkpoint written,
reload identical, resume exact; plus the one-forward contract and the loss wiring."""

import json
import math
import random

import pytest
import torch
from safetensors.torch import load_file

from rlhf.models import build_tiny_lm, load_reward_model, save_model
from rlhf.commands.reward import RewardConfig, pair_rewards, pearson, reward_loss, train_reward
from rlhf.tasks.sentiment import build_tokenizer, gold_score, sample_review

TINY = dict(hidden_size=32, num_layers=2, num_heads=2, intermediate_size=64)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A tiny LM directory and preference files labelled by the gold judge (chosen = higher VADER score)."""
    root = tmp_path_factory.mktemp("reward")
    tok = build_tokenizer()
    save_model(build_tiny_lm(tok, "llama", seed=0, **TINY), tok, root / "lm")
    rng = random.Random(0)

    def pairs(n):
        rows = []
        while len(rows) < n:
            p, a = sample_review(rng)
            _, b = sample_review(rng)
            ga, gb = gold_score([a, b])
            if a == b or ga == gb:
                continue
            if ga < gb:
                a, b, ga, gb = b, a, gb, ga
            rows.append({"prompt": p, "chosen": a, "rejected": b, "p_chosen": 0.8})
        return rows

    for name, n in (("train", 96), ("test", 32)):
        (root / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in pairs(n)))
    gold = [sample_review(rng) for _ in range(20)]
    (root / "gold.jsonl").write_text("".join(
        json.dumps({"prompt": p, "response": c, "score": gold_score([c])[0]}) + "\n" for p, c in gold))
    return root, tok


def _cfg(root, out, **kw):
    base = dict(output_dir=str(root / out), model=str(root / "lm"), train_data=str(root / "train.jsonl"),
                eval_data=str(root / "test.jsonl"), gold_eval_data=str(root / "gold.jsonl"), batch_size=16,
                max_steps=6, lr=3e-3, log_every=1, eval_every=3, tensorboard=False)
    return RewardConfig(**{**base, **kw})


def _metrics(path):
    return [json.loads(x) for x in (path / "metrics.jsonl").read_text().splitlines()]


def test_smoke_run_trains_saves_and_reloads_identically(setup):
    root, tok = setup
    cfg = _cfg(root, "run", center_coef=0.01)
    summary = train_reward(cfg)
    out = root / "run"
    # finite loss and the metrics TRL users know, train and held-out
    rows = _metrics(out)
    train_rows = [r for r in rows if "train/loss" in r]
    assert len(train_rows) == 6 and all(torch.isfinite(torch.tensor(r["train/loss"])) for r in train_rows)
    for key in ("train/accuracy", "train/margin", "train/mean_reward", "train/min_reward", "train/max_reward",
                "train/center_loss", "train/grad_norm"):
        assert key in train_rows[-1]
    evals = [r for r in rows if "eval/accuracy" in r]
    assert [r["step"] for r in evals] == [0, 3, 6]
    assert {"eval/loss", "eval/margin", "eval/gold_pearson", "eval/bayes_accuracy"} <= set(evals[-1])
    assert evals[-1]["eval/bayes_accuracy"] == pytest.approx(0.8)
    acc = evals[-1]["eval/accuracy"]  # every p_chosen is 0.8: expected accuracy = 0.8 acc + 0.2 (1 - acc)
    assert evals[-1]["eval/expected_accuracy"] == pytest.approx(0.8 * acc + 0.2 * (1 - acc))
    assert summary["steps"] == 6 and summary["data"]["train"]["pairs"] == 96 and summary["train_pairs_per_second"] > 0
    assert {"eval_accuracy", "initial_eval_accuracy", "eval_gold_pearson"} <= set(summary)
    # parameters changed: the transformer and the new head
    init = load_reward_model(str(root / "lm"), tok)
    final = load_file(str(out / "model.safetensors"))
    init_sd = init.state_dict()
    q = "model.layers.0.self_attn.q_proj.weight"
    assert not torch.equal(final[q], init_sd[q])
    assert "score.weight" in final and "lm_head.weight" not in final
    # checkpoint written, holding the same weights as the final HF directory
    ckpt = out / "checkpoints" / "step-0000006"
    assert (ckpt / "trainer_state.json").is_file()
    ck = load_file(str(ckpt / "model.safetensors"))
    assert all(torch.equal(ck[k], final[k]) for k in ck if k in final)
    # reload identical: the saved directory scores exactly like the trained in-memory weights
    from transformers import AutoModelForSequenceClassification

    plain = AutoModelForSequenceClassification.from_pretrained(str(out)).eval()
    init.load_state_dict(final, strict=False)
    from rlhf.pairs import PreferenceCollator, build_preference_dataset

    examples, _ = build_preference_dataset(root / "test.jsonl", tok)
    batch = PreferenceCollator(tok.pad_token_id)(examples[:8])
    with torch.no_grad():
        a = torch.cat(pair_rewards(init.eval(), batch))
        b = torch.cat(pair_rewards(plain, batch))
    assert torch.equal(a, b)


def test_one_forward_per_micro_batch_and_margin_column(setup):
    root, tok = setup
    from rlhf.pairs import PreferenceCollator, build_preference_dataset

    model = load_reward_model(str(root / "lm"), tok)
    calls = []
    model.register_forward_hook(lambda m, args, kwargs_out: calls.append(1))
    examples, _ = build_preference_dataset(root / "train.jsonl", tok)
    batch = PreferenceCollator(tok.pad_token_id)(examples[:4])
    cfg = _cfg(root, "unused")
    loss, stats = reward_loss(model, batch, margin=cfg.margin, center_coef=cfg.center_coef)
    assert len(calls) == 1 and "train/loss" not in stats and stats["train/num_tokens"] > 0
    with torch.no_grad():
        c, r = pair_rewards(model, batch)
    expect = -torch.nn.functional.logsigmoid(c - r - 0.7).mean()
    batch["margin"] = torch.full((4,), 0.7)
    loss_m, _ = reward_loss(model, batch, margin=cfg.margin, center_coef=cfg.center_coef)
    assert float(loss_m.detach()) == pytest.approx(float(expect), rel=1e-5)


def test_resume_continues_exactly(setup):
    root, tok = setup
    full = train_reward(_cfg(root, "full", save_every=3, eval_every=0, gold_eval_data=None))
    cfg = _cfg(root, "cut", save_every=3, eval_every=0, gold_eval_data=None)
    train_reward(cfg)
    # simulate a run killed after its step-3 checkpoint
    import shutil

    shutil.rmtree(root / "cut" / "checkpoints" / "step-0000006")
    (root / "cut" / "model.safetensors").unlink()
    resumed = train_reward(cfg, resume=True)
    assert resumed["resumed_from"].endswith("step-0000003") and resumed["steps"] == full["steps"] == 6
    a, b = load_file(str(root / "full" / "model.safetensors")), load_file(str(root / "cut" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["initial_eval_accuracy"] == full["initial_eval_accuracy"]


def test_pearson_and_config_checks():
    import numpy as np

    x, y = [1.0, 2.0, 3.0, -1.0], [2.0, 4.0, 6.5, 0.3]
    assert pearson(x, y) == pytest.approx(float(np.corrcoef(x, y)[0, 1]), rel=1e-12)
    assert pearson([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) == 0.0
    from rl_core.infra.config import ConfigError

    with pytest.raises(ConfigError, match="center_coef"):
        RewardConfig(center_coef=-1.0)
    with pytest.raises(ConfigError, match="model"):
        RewardConfig(model=" ")


def test_utility_pearson_is_reported_where_the_gold_rows_carry_a_utility(setup, tmp_path):
    from rlhf.commands.reward import load_gold_eval, target_pearsons

    root, tok = setup
    rows = [json.loads(x) for x in (root / "gold.jsonl").read_text().splitlines()]
    utility = [r["score"] + (i % 3 == 0) for i, r in enumerate(rows)]  # gold plus a term gold cannot see
    path = tmp_path / "gold_u.jsonl"
    path.write_text("".join(json.dumps({**r, "utility": u}) + "\n" for r, u in zip(rows, utility)))
    summary = train_reward(_cfg(root, "run_u", gold_eval_data=str(path), max_steps=2, eval_every=0))
    assert {"eval_gold_pearson", "eval_utility_pearson"} <= set(summary)
    # against a naive Pearson of the saved model's scores with each target
    from rlhf.models import load_reward_model
    from rlhf.reward_model import score_sequences

    model = load_reward_model(str(root / "run_u"), tok).eval()
    seqs, targets = load_gold_eval(str(path), tok, max_length=64)
    assert targets["utility"] == pytest.approx(utility)
    scores = score_sequences(model, seqs, pad_token_id=tok.pad_token_id, batch_size=8)

    def naive(x, y):
        mx, my = sum(x) / len(x), sum(y) / len(y)
        return sum((a - mx) * (b - my) for a, b in zip(x, y)) / math.sqrt(
            sum((a - mx) ** 2 for a in x) * sum((b - my) ** 2 for b in y))

    assert summary["eval_utility_pearson"] == pytest.approx(naive(scores, utility), abs=1e-5)
    assert summary["eval_gold_pearson"] == pytest.approx(naive(scores, targets["gold"]), abs=1e-5)
    assert target_pearsons(model, tok, seqs, targets, 8) == pytest.approx(
        {"gold_pearson": summary["eval_gold_pearson"], "utility_pearson": summary["eval_utility_pearson"]}, abs=1e-5)
    # rows without a utility: gold only
    assert "eval_utility_pearson" not in train_reward(_cfg(root, "run_g", max_steps=1, eval_every=0))


# ----------------------------------------------------------------------------- pairs that share responses
def _all_pairs(n_prompts, k, seed):
    """All k(k-1)/2 pairs of k completions of each of n_prompts openings, chosen = higher gold score, with
    margins that differ from pair to pair."""
    rng = random.Random(seed)
    found: dict[str, list[str]] = {}
    while sum(len(v) == k for v in found.values()) < n_prompts:
        p, c = sample_review(rng)
        rs = found.setdefault(p, [])
        if len(rs) < k and c not in rs and gold_score([c])[0] not in gold_score(rs):
            rs.append(c)
    rows = []
    for p, rs in found.items():
        if len(rs) == k:
            for i in range(k):
                for j in range(i + 1, k):
                    a, b = sorted((rs[i], rs[j]), key=lambda t: -gold_score([t])[0])
                    rows.append({"prompt": p, "chosen": a, "rejected": b, "margin": 0.1 * (len(rows) % 3)})
    return rows


def test_response_groups_are_the_pairs_linked_by_a_shared_response():
    from rlhf.pairs import response_groups

    def ex(p, c, r):
        return {"prompt_ids": [p], "chosen_ids": [c], "rejected_ids": [r]}

    # prompt 1: a-b, c-d (apart), then b-c links them; prompt 2: the same response ids, another prompt
    examples = [ex(1, 10, 11), ex(1, 12, 13), ex(2, 10, 11), ex(1, 11, 12), ex(3, 5, 6)]
    assert response_groups(examples, max_pairs=8) == [[0, 1, 3], [2], [4]]
    assert response_groups(examples, max_pairs=2) == [[0, 1], [3], [2], [4]]

    # against a naive closure: i, j in one group iff linked by a chain of shared (prompt, response)
    rng = random.Random(0)
    examples = [ex(rng.randrange(3), rng.randrange(8), rng.randrange(8)) for _ in range(40)]
    sides = [{(e["prompt_ids"][0], e["chosen_ids"][0]), (e["prompt_ids"][0], e["rejected_ids"][0])} for e in examples]
    reach = [{i} for i in range(len(examples))]
    for _ in range(len(examples)):
        reach = [set().union(*(reach[j] for j in range(len(examples))
                               if sides[j] & set().union(*(sides[k] for k in r)))) for r in reach]
    groups = response_groups(examples, max_pairs=len(examples))
    assert sorted(i for g in groups for i in g) == list(range(len(examples)))
    assert all(set(g) == reach[g[0]] for g in groups)


def test_grouped_batch_gives_each_pair_its_own_rewards_and_loss(setup, tmp_path):
    """A batch of groups runs each distinct response once; every pair's rewards, its BT loss and the gradients
    equal those of the same pairs collated one per row."""
    from rlhf.pairs import PreferenceCollator, ResponseCoverCollator, build_preference_dataset, response_groups

    root, tok = setup
    path = tmp_path / "all.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _all_pairs(3, 4, seed=1)))
    examples, _ = build_preference_dataset(path, tok)
    groups = response_groups(examples, max_pairs=16)
    assert [len(g) for g in groups] == [6, 6, 6]
    plain = PreferenceCollator(tok.pad_token_id)
    grouped = ResponseCoverCollator(plain)([[examples[i] for i in g] for g in groups])
    flat = plain([examples[i] for g in groups for i in g])
    assert grouped["chosen_input_ids"].shape[0] == 6 and flat["chosen_input_ids"].shape[0] == 18
    assert torch.equal(grouped["margin"], flat["margin"]) and len(set(flat["margin"].tolist())) == 3
    model = load_reward_model(str(root / "lm"), tok)
    cfg = _cfg(root, "unused", center_coef=0.01)
    out = {}
    for name, batch in (("grouped", grouped), ("flat", flat)):
        model.zero_grad()
        loss, stats = reward_loss(model, batch, margin=cfg.margin, center_coef=cfg.center_coef)
        loss.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters()}
        out[name] = (float(loss.detach()), stats["train/accuracy"], grads)
    assert out["grouped"][0] == pytest.approx(out["flat"][0], rel=1e-5)
    assert out["grouped"][1] == out["flat"][1]
    for n, g in out["flat"][2].items():
        torch.testing.assert_close(out["grouped"][2][n], g, atol=1e-6, rtol=1e-4, msg=n)
    # a batch in which no response recurs is the plain one
    alone = [[examples[groups[0][0]]], [examples[groups[1][0]]]]
    assert ResponseCoverCollator(plain)(alone).keys() == plain([g[0] for g in alone]).keys()


def test_group_responses_trains_on_groups_and_leaves_other_data_alone(setup, tmp_path):
    root, tok = setup
    path = tmp_path / "all.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _all_pairs(8, 4, seed=2)))
    seen = []
    import rlhf.commands.reward as reward

    real = reward.reward_loss
    reward.reward_loss = lambda m, b, **kw: seen.append(reward.batch_pairs(b)) or real(m, b, **kw)
    try:
        summary = train_reward(_cfg(root, "grouped", train_data=str(path), batch_size=12, max_steps=0, num_epochs=1,
                                    eval_every=0, gold_eval_data=None))
    finally:
        reward.reward_loss = real
    # 8 groups of 6 pairs, 2 groups a batch: 4 steps of 12 pairs, all 48 pairs once
    assert summary["steps"] == 4 and seen == [12, 12, 12, 12]
    # data where no response recurs: the same run with the option on and off, bit for bit
    a = train_reward(_cfg(root, "on", max_steps=3, eval_every=0, gold_eval_data=None))
    b = train_reward(_cfg(root, "off", max_steps=3, eval_every=0, gold_eval_data=None, group_responses=False))
    assert a["train_loss"] == b["train_loss"]
    wa, wb = load_file(str(root / "on" / "model.safetensors")), load_file(str(root / "off" / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_group_responses_resume_continues_exactly(setup, tmp_path):
    import shutil

    root, _ = setup
    path = tmp_path / "all.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _all_pairs(8, 4, seed=3)))
    kw = dict(train_data=str(path), batch_size=12, max_steps=4, save_every=2, eval_every=0, gold_eval_data=None)
    train_reward(_cfg(root, "g_full", **kw))
    cfg = _cfg(root, "g_cut", **kw)
    train_reward(cfg)
    shutil.rmtree(root / "g_cut" / "checkpoints" / "step-0000004")
    (root / "g_cut" / "model.safetensors").unlink()
    assert train_reward(cfg, resume=True)["resumed_from"].endswith("step-0000002")
    a, b = load_file(str(root / "g_full" / "model.safetensors")), load_file(str(root / "g_cut" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_held_out_metrics_from_each_distinct_response_once(setup, tmp_path):
    """The held-out evaluation collates each batch's distinct responses once: the same sums as the pairs one
    per row, from fewer rows (all pairs of 4 responses per prompt, in file order)."""
    from rlhf.commands.reward import reward_eval_sums
    from rlhf.pairs import PreferenceCollator, ResponseCoverCollator, build_preference_dataset

    root, tok = setup
    path = tmp_path / "all.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _all_pairs(4, 4, seed=4)))
    examples, _ = build_preference_dataset(path, tok)
    model = load_reward_model(str(root / "lm"), tok).eval()
    plain = PreferenceCollator(tok.pad_token_id)
    covered = ResponseCoverCollator(plain, grouped=False)(examples[:16])
    assert covered["chosen_input_ids"].shape[0] < 16
    with torch.no_grad():
        a = reward_eval_sums(model, covered)
        b = reward_eval_sums(model, plain(examples[:16]))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-5, msg=k)
