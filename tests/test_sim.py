"""Simulated deployment: real robosuite, real torch (kept to a few seconds per test)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("robosuite")
torch = pytest.importorskip("torch")

from actprobe.clients.sim.demos import run_expert_episode  # noqa: E402
from actprobe.clients.sim.experts import make_expert  # noqa: E402
from actprobe.clients.sim.flow_policy import DEFAULT_DIR, FlowChunkPolicy, PolicyConfig  # noqa: E402
from actprobe.clients.sim.rollout import EpisodeRunner, Perturbations  # noqa: E402
from actprobe.clients.sim.tasks import OBS_DIM, TASK_NAMES, get_task, make_env  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def policy():
    return FlowChunkPolicy.load()


@pytest.mark.parametrize("task", ["lift", "stack"])
def test_expert_succeeds_on_seeded_episode(task):
    spec = get_task(task)
    env = make_env(spec)
    try:
        obs, acts, ok, steps = run_expert_episode(env, make_expert(task, env), spec, seed=3)
    finally:
        env.close()
    assert ok, f"{task} expert failed on seed 3"
    assert obs.shape == (steps, OBS_DIM) and acts.shape == (steps, 7)
    assert np.all(np.abs(acts) <= 1.0)


def test_every_task_builds_an_observation_vector():
    for name in TASK_NAMES:
        spec = get_task(name)
        env = make_env(spec)
        try:
            v = spec.obs_vector(env.reset())
        finally:
            env.close()
        assert v.shape == (OBS_DIM,) and v.dtype == np.float32 and np.all(np.isfinite(v))


def test_shipped_policy_loads_and_is_small(policy):
    assert (DEFAULT_DIR / "policy.safetensors").stat().st_size < 5_000_000
    cfg = json.loads((DEFAULT_DIR / "policy.json").read_text())
    assert cfg["horizon"] == 16 and cfg["stride"] == 8 and cfg["action_dim"] == 7
    assert set(cfg["tasks"]) == set(TASK_NAMES)
    assert policy.n_params() < 1_000_000


def test_policy_emits_chunks_with_fresh_noise(policy):
    spec = get_task("lift")
    env = make_env(spec)
    try:
        o = spec.obs_vector(env.reset())
    finally:
        env.close()
    a = policy.sample(o, "lift")
    b = policy.sample(o, "lift")
    assert a.shape == (16, 7) and a.dtype == np.float32
    assert np.all(np.abs(a) <= 1.0)
    assert not np.allclose(a, b), "two queries on the same observation must differ (fresh noise)"
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    np.testing.assert_allclose(policy.sample(o, "lift", g1), policy.sample(o, "lift", g2))


def test_untrained_policy_round_trips_through_safetensors(tmp_path):
    cfg = PolicyConfig(tasks=["lift", "stack"], hidden=32, depth=1, obs_mean=[0.0] * 32, obs_std=[1.0] * 32,
                       act_mean=[0.0] * 7, act_std=[1.0] * 7)
    p = FlowChunkPolicy(cfg)
    p.save(tmp_path)
    q = FlowChunkPolicy.load(tmp_path)
    o = np.zeros(32, np.float32)
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    np.testing.assert_allclose(p.sample(o, "stack", g1), q.sample(o, "stack", g2), atol=1e-6)
    assert not any(f.suffix in (".pt", ".pkl", ".pickle") for f in tmp_path.iterdir())


def test_short_rollout_records_chunks_strides_outcome(policy):
    runner = EpisodeRunner(policy, horizon_scale=0.25)
    try:
        r = runner.run("lift", seed=1)
        stopped = runner.run("lift", seed=2, on_chunk=lambda k, chunk, s: k == 2)
        pert = runner.run("lift", seed=3, perturb=Perturbations(obs_noise=0.01, action_noise=0.1, push=20.0,
                                                                  obj_shift=0.02))
    finally:
        runner.close()
    assert r.outcome in ("success", "failure") and r.steps <= runner.budget(get_task("lift"))
    assert len(r.chunks) == len(r.strides) >= 1
    assert all(c.shape == (16, 7) for c in r.chunks)
    assert r.strides[0] == 0 and all(s == 8 for s in r.strides[1:])
    assert len(r.chunks) == -(-r.steps // 8)
    assert not any(r.perturbations[k] for k in ("obs_noise", "action_noise", "push", "obj_shift"))
    assert stopped.stopped_early and len(stopped.chunks) == 3 and stopped.steps == 16
    assert pert.perturbations["obs_noise"] == 0.01 and pert.perturbations["push"] == 20.0
    assert "push_step" in pert.perturbations and len(pert.perturbations["obj_shift_xy"]) == 2


@pytest.mark.parametrize("steps", [1, 20, 40])
def test_train_policy_runs_any_number_of_steps(steps):
    """--steps 20 had divided by zero in the one-cycle schedule (a warm-up of exactly one step)."""
    from actprobe.clients.sim.demos import DemoSet
    from actprobe.clients.sim.train_policy import train

    rng = np.random.default_rng(0)
    n = 64
    ds = DemoSet(rng.normal(size=(n, OBS_DIM)).astype(np.float32), rng.normal(size=(n, 7)).astype(np.float32),
                 np.zeros(n, np.int16), np.repeat(np.arange(4), n // 4).astype(np.int32), ("lift",))
    policy = train(ds, horizon=4, stride=2, hidden=16, depth=1, steps=steps, batch=8, log=lambda _line: None)
    assert policy.cfg.horizon == 4
