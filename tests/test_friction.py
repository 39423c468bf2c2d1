"""The sliding-friction estimate from the FT sensor: known coefficients recovered, honest intervals.

Fast tests put a known Coulomb friction into the virtual experiment's own kinematics (MuJoCo's
motion, FT lateral force replaced by -mu N v̂ plus coloured noise); the slow test recovers the
friction coefficient of symslide's own closed loop at three values.
"""

import numpy as np
import pytest

import symslide as ss
from symslide.friction import sliding_friction, sliding_samples, tip_velocity_body
from symslide.io.log import Log, LogError


def with_friction(log: Log, mu: float, noise: float = 0.1, seed: int = 0, memory: float = 0.5) -> Log:
    """The log with its FT lateral force replaced by Coulomb friction of `mu` and AR(1) noise.

    The virtual experiment's own FT residual while sliding is about 0.09 N (std).
    """
    v = tip_velocity_body(log)[:, :2]
    unit = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    push = np.clip(-log["ft_fz"], 0.0, None)
    rng = np.random.default_rng(seed)
    white = rng.normal(0.0, noise, size=(len(log), 2))
    coloured = np.zeros_like(white)
    for k in range(1, len(log)):
        coloured[k] = memory * coloured[k - 1] + np.sqrt(1 - memory**2) * white[k]
    f_t = -mu * push[:, None] * unit + coloured
    data = dict(log.data)
    data["ft_fx"], data["ft_fy"] = f_t[:, 0], f_t[:, 1]
    return Log(meta=log.meta, data=data)


@pytest.fixture(scope="module")
def experiment() -> Log:
    return ss.data.virtual_experiment()


@pytest.mark.parametrize("mu", [0.02, 0.04, 0.08])
def test_known_friction_is_recovered_within_its_interval(experiment, mu):
    est = sliding_friction(with_friction(experiment, mu, seed=int(mu * 1000)))
    assert abs(est.mu - mu) <= 0.1 * mu
    assert est.ci[0] <= mu <= est.ci[1], (mu, est.ci)
    assert set(est.per_direction) == {"+x", "-x", "+y", "-y"}
    for d in est.per_direction.values():
        assert abs(d["mu"] - mu) <= 0.25 * mu  # a quarter of the samples each


def test_interval_covers_the_truth_at_about_its_level(experiment):
    # 40 noise seeds at mu = 0.04: a 95 % interval that ignored the noise's correlation would miss
    # far more often than 1 in 20.
    logs = (with_friction(experiment, 0.04, noise=0.6, seed=s, memory=0.95) for s in range(40))
    hits = [sliding_friction(log, n_boot=400).ci for log in logs]
    covered = np.mean([lo <= 0.04 <= hi for lo, hi in hits])
    assert covered >= 0.8, covered


def test_direction_dependent_friction_is_reported_per_direction(experiment):
    v = tip_velocity_body(experiment)[:, 0]
    log = with_friction(experiment, 0.03, noise=0.1)
    data = dict(log.data)
    along_x = np.abs(v) >= np.abs(tip_velocity_body(experiment)[:, 1])
    data["ft_fx"] = np.where(along_x, data["ft_fx"] * 2.0, data["ft_fx"])  # x: 0.06, y: 0.03
    est = sliding_friction(Log(meta=log.meta, data=data))
    assert est.per_direction["+x"]["mu"] == pytest.approx(0.06, rel=0.1)
    assert est.per_direction["+y"]["mu"] == pytest.approx(0.03, rel=0.1)
    assert 0.03 < est.mu < 0.06


def test_sliding_needs_speed_and_push(experiment):
    mask = sliding_samples(experiment)
    speed = np.hypot(*tip_velocity_body(experiment)[:, :2].T)
    assert np.all(speed[mask] >= 0.02) and np.all(-experiment["ft_fz"][mask] > 0)
    assert not mask[experiment.t < 3.0].any()  # the approach: no contact yet


def test_no_sliding_is_an_error_that_says_so(experiment):
    still = experiment.slice(0.0, 2.5)
    with pytest.raises(LogError, match="samples slide in full contact.*needs 20"):
        sliding_friction(still)


def test_missing_ft_columns_are_named(experiment):
    data = {k: v for k, v in experiment.data.items() if not k.startswith("ft_")}
    with pytest.raises(LogError, match="sliding-friction estimate needs column.*ft_fx"):
        sliding_friction(Log(meta=experiment.meta, data=data))


@pytest.mark.slow
def test_closed_loop_friction_is_recovered():
    from symslide.loop import simulate_batch

    base = ss.load_scenario("ceiling-push-3wheel")
    mus = (0.02, 0.04, 0.08)
    results = simulate_batch([base.replace(contact={"mu_roll": m, "mu_lateral": m}) for m in mus])
    for mu, res in zip(mus, results):
        assert res.summary["status"] == "completed"
        est = sliding_friction(res.log)
        assert abs(est.mu - mu) <= 0.1 * mu, (mu, est.mu)


def test_full_contact_without_contact_sensing_uses_the_pressure_sensors(experiment):
    from symslide.friction import full_contact

    data = dict(experiment.data)
    data["contact_mask"] = np.zeros(len(experiment))  # a controller without contact sensing
    blind = Log(meta=experiment.meta, data=data)
    loaded = np.all(np.stack([experiment[f"fn_{i}"] for i in (1, 2, 3)]) > 1.0, axis=0)
    assert np.array_equal(full_contact(blind), loaded)
    assert sliding_friction(blind).mu == pytest.approx(sliding_friction(experiment).mu, rel=0.05)
    no_sensors = Log(meta=experiment.meta, data={k: v for k, v in data.items() if not k.startswith("fn_")})
    assert full_contact(no_sensors).all()


def test_mujoco_board_friction_is_recovered_in_the_surface_frame():
    """MuJoCo (another engine) slides on a soft board of mu = 0.06: the body pitches about 0.5 deg
    while sliding (the friction couple presses the wheels unevenly), so the body-frame force
    ratio reads about 0.07; split along the surface normal it is the board's 0.06."""
    pytest.importorskip("mujoco")
    from symslide.loop.python import simulate
    from symslide.sim.mujoco_peer import corpus_scenario
    from symslide.sim.scenario import scenario_from_dict

    raw = corpus_scenario(1)
    raw["scenario"]["duration"] = 7.0
    log = simulate(scenario_from_dict(raw), plant="mujoco").log
    est = sliding_friction(log)
    assert est.mu == pytest.approx(raw["contact"]["mu_roll"], rel=0.01), est
    mask = sliding_samples(log)
    pitch = np.degrees(np.abs(np.arcsin(log.rotation()[mask][:, 0, 2])))
    assert np.median(pitch) > 0.3
    v = tip_velocity_body(log)[mask, :2]
    body_ratio = (-np.einsum("ni,ni->n", np.stack([log["ft_fx"], log["ft_fy"]], -1)[mask],
                             v / np.linalg.norm(v, axis=1, keepdims=True)).sum() / -log["ft_fz"][mask].sum())
    assert body_ratio > 1.1 * est.mu
