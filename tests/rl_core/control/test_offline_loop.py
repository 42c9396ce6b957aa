"""rl_core.control.offline: the recorded Minari data set is the episodes that were played, and each
algorithm trains for a few steps on it (finite losses, parameters move, the checkpoint reloads)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from rl_core.control.offline import (
    build_networks,
    collect,
    load_offline_agent,
    load_transitions,
    train_offline,
    update,
)
from rl_core.control.offline_config import OfflineConfig
from rl_core.infra.config import UserError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("offline")
    cfg = OfflineConfig(mode="collect", output_dir=str(root / "collect"), datasets_dir=str(root / "datasets"),
                        dataset="cartpole/random-v0", sources=["random"], source_episodes=[12], seed=3)
    summary = collect(cfg)
    return cfg, summary


def test_collected_data_set_holds_the_played_episodes(dataset):
    cfg, summary = dataset
    data = load_transitions(cfg.datasets_dir, cfg.dataset)
    assert summary["episodes"] == 12 == len(data["episode_returns"])
    N = summary["steps"]
    assert data["obs"].shape == (N, 4) and data["next_obs"].shape == (N, 4) and data["actions"].shape == (N,)
    assert data["actions"].dtype == torch.int64 and set(data["actions"].tolist()) <= {0, 1}
    # CartPole pays 1 per step: an episode's return is its length, and its mean is the summary's
    assert data["rewards"].sum().item() == N
    assert np.mean(data["episode_returns"]) == pytest.approx(summary["mean_return"])
    assert summary["sources"][0]["mean_return"] == pytest.approx(summary["mean_return"])
    # random CartPole episodes end by falling (terminated), one terminal step per episode
    assert int(data["terminated"].sum()) == 12
    # within an episode, s' of step t is s of step t + 1
    ends = torch.cumsum(torch.tensor([int(r) for r in data["episode_returns"]]), 0) - 1
    inside = torch.ones(N, dtype=torch.bool)
    inside[ends] = False
    torch.testing.assert_close(data["next_obs"][:-1][inside[:-1]], data["obs"][1:][inside[:-1]])


def test_recollecting_same_seed_gives_the_same_data(dataset, tmp_path):
    cfg, summary = dataset
    again = collect(dataclasses.replace(cfg, output_dir=str(tmp_path / "c"), datasets_dir=str(tmp_path / "d")))
    assert again["steps"] == summary["steps"] and again["mean_return"] == summary["mean_return"]


@pytest.mark.parametrize("algo", ["bc", "iql", "cql"])
def test_each_algorithm_trains_a_few_steps_and_its_checkpoint_reloads(dataset, tmp_path, algo):
    cfg, _ = dataset
    out = tmp_path / algo
    tcfg = OfflineConfig(mode="train", algo=algo, output_dir=str(out), datasets_dir=cfg.datasets_dir,
                         dataset=cfg.dataset, steps=200, batch_size=32, hidden_sizes=[16, 16], eval_every=100,
                         eval_episodes=2, log_every=50, plot=True, seed=0)
    torch.manual_seed(0)
    before = {k: [p.detach().clone() for p in v.parameters()] for k, v in build_networks(tcfg, 4, {
        "kind": "discrete", "n": 2}).items()}
    summary = train_offline(tcfg)
    assert (out / "checkpoint.pt").is_file() and (out / "learning_curve.png").is_file()
    assert [e["step"] for e in summary["evals"]] == [100, 200]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [v for r in rows for k, v in r.items() if k.startswith("loss/")]
    assert losses and all(np.isfinite(losses))
    # same seed, same initial networks: training moved every trained network
    _, nets, std = load_offline_agent(out)
    for name, params in before.items():
        if name == "q_target" and algo == "bc":
            continue
        moved = any(not torch.equal(p0, p1) for p0, p1 in zip(params, nets[name].parameters()))
        assert moved, name
    # the reloaded agent acts like the trained one: same online evaluation
    from rl_core.control.offline import greedy_action_fn

    obs = torch.randn(5, 4).numpy()
    act = greedy_action_fn(tcfg, nets, std)
    assert act(obs).shape == (5,)
    _, nets2, std2 = load_offline_agent(out / "checkpoint.pt")
    np.testing.assert_array_equal(greedy_action_fn(tcfg, nets2, std2)(obs), act(obs))


def test_iql_value_tracks_an_upper_expectile_of_q():
    """One IQL update on a fixed batch: V moves toward the expectile of Q(s, a_data) (above the mean for
    expectile > 0.5), the mechanism by which IQL improves on the data without querying unseen actions."""
    cfg = OfflineConfig(algo="iql", hidden_sizes=[8], lr=1e-2, expectile=0.9)
    torch.manual_seed(0)
    nets = build_networks(cfg, 2, {"kind": "discrete", "n": 2})
    opt = {k: torch.optim.Adam(v.parameters(), lr=cfg.lr) for k, v in nets.items() if k != "q_target"}
    s = torch.zeros(64, 2)  # one state, two actions of different value in the data
    batch = {"obs": s, "actions": torch.arange(64) % 2, "rewards": torch.zeros(64), "next_obs": s,
             "terminated": torch.ones(64, dtype=torch.bool)}
    with torch.no_grad():  # fix the target Q: action 0 worth 0, action 1 worth 1
        for head in nets["q_target"]:
            head[-1].weight.zero_()
            head[-1].bias.copy_(torch.tensor([0.0, 1.0]))
    for _ in range(300):
        update(cfg, nets, opt, batch)
        with torch.no_grad():
            for head in nets["q_target"]:  # keep the target fixed (undo the Polyak step)
                head[-1].weight.zero_()
                head[-1].bias.copy_(torch.tensor([0.0, 1.0]))
    v = nets["value"](s[:1]).item()
    assert v == pytest.approx(0.9, abs=0.05)  # the 0.9-expectile of {0, 1} (equal mass) is 0.9


def test_cql_on_box_actions_and_missing_data_are_one_line_errors(dataset, tmp_path):
    cfg, _ = dataset
    with pytest.raises(UserError, match="needs a Discrete action space"):
        build_networks(OfflineConfig(algo="cql", env_id="Pendulum-v1"), 3, {"kind": "box", "dim": 1})
    with pytest.raises(UserError, match="no data set 'cartpole/none-v0'"):
        load_transitions(cfg.datasets_dir, "cartpole/none-v0")
    with pytest.raises(UserError, match="does not match"):
        train_offline(OfflineConfig(env_id="Acrobot-v1", output_dir=str(tmp_path / "x"),
                                    datasets_dir=cfg.datasets_dir, dataset=cfg.dataset, steps=1))
