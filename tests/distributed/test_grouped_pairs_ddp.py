"""Pairs that share responses (``group_responses``) under DDP (``accelerate launch``, 2 CPU processes, gloo):
`rlhf reward` and `rlhf dpo` on all pairs of 4 or 3 responses per prompt (groups of 6 or 3 pairs), each process a
batch of whole groups, agree with one process on twice the batch: the step's loss is the mean over the global
batch's pairs, not the mean of the processes' means."""

from __future__ import annotations

import json
import random
import sys

import pytest

from cli.main import main
from tests.distributed.test_launch import accelerate_config, run_launch
from tests.rlhf.tiny_models import build_all


def _all_pairs(path, ks: list[int], seed: int) -> None:
    """All pairs of ks[i] responses for the i-th of len(ks) openings, chosen = the higher gold score."""
    from rlhf.tasks.sentiment import gold_score, sample_review

    rng = random.Random(seed)
    found: dict[str, list[str]] = {}
    while len(found) < len(ks) or any(len(rs) < k for rs, k in zip(found.values(), ks)):
        p, c = sample_review(rng)
        if p not in found and len(found) == len(ks):
            continue
        rs = found.setdefault(p, [])
        k = ks[list(found).index(p)]
        if len(rs) < k and c not in rs and gold_score([c])[0] not in gold_score(rs):
            rs.append(c)
    rows = [{"prompt": p, "chosen": a, "rejected": b}
            for p, rs in found.items() for i in range(len(rs)) for j in range(i + 1, len(rs))
            for a, b in [sorted((rs[i], rs[j]), key=lambda t: -gold_score([t])[0])]]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


@pytest.mark.parametrize("stage", ["reward", "dpo"])
def test_grouped_pairs_on_two_processes_equal_one(tmp_path, stage):
    from safetensors.torch import load_file

    model = build_all(tmp_path / "models", ["llama"])["llama"].path
    data = tmp_path / "pairs.jsonl"
    _all_pairs(data, [4, 3] * 4, seed=0)  # 8 groups of 6 or 3 pairs: 36 pairs, 4.5 a group
    # group_by_length off: the order of the groups is then a function of seed and epoch alone; at seed 1 both steps
    # pair a group of 6 with one of 3, so a mean of the processes' means would differ from the mean over pairs
    common = [stage, "--seed", "1", "--model", str(model), "--train_data", str(data), "--eval_data", "null",
              "--max_length", "64", "--max_steps", "2", "--lr", "1e-2", "--tensorboard", "false",
              "--group_by_length", "false",
              "--save_every", "0", "--threads", "1"]
    if stage == "dpo":
        common += ["--save_models", "false"]
    two = tmp_path / "two"
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--config_file",
           str(accelerate_config(tmp_path / "acc.yaml")), "-m", "cli.main", *common, "--output_dir", str(two),
           "--batch_size", "6"]  # round(6 / 4.5): one group a process (and no group cut at batch_size)
    proc = run_launch(cmd, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "groups that share responses, 1 groups a batch" in proc.stderr
    assert main([*common, "--output_dir", str(tmp_path / "one"), "--batch_size", "9"]) == 0  # two groups
    a, b = load_file(str(two / "model.safetensors")), load_file(str(tmp_path / "one" / "model.safetensors"))
    assert a.keys() == b.keys()
    # The two splits pad their rows differently, so gradients agree to float rounding; Adam's first steps move a
    # weight by about lr whatever its gradient's size, so the few whose gradient is near 0 can move either way
    # (measured: 2 of 37,824 weights, 2.2e-4; with the processes' means averaged instead, 19,426 of them, 0.03).
    off = sum(int(((a[k] - b[k]).abs() > 1e-5).sum()) for k in a)
    assert off <= 1e-3 * sum(a[k].numel() for k in a), off
    one, two_ = (json.loads((d / "summary.json").read_text()) for d in (tmp_path / "one", two))
    assert one["train_loss"] == pytest.approx(two_["train_loss"], rel=1e-5)  # 0.69848 against 0.69525 averaged
    if stage == "dpo":
        assert one["train_pairs"] == two_["train_pairs"] and one["train_pairs"] in (9, 12, 18)
