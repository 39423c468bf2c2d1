"""Benchmarks of DESIGN.md's Targets: `python benchmarks/run.py [--only NAME] [--quick] [--out PATH]`.

Each benchmark measures a rate and, in the same run, its peer; results.json records both and
their ratio, because these machines are noisy. Register a new benchmark with ``@benchmark``:
a function of the parsed arguments returning a ``Result`` or a list of them.
"""

import os

# One core: pin BLAS/OpenMP pools to one thread before numpy is imported, and the process to one CPU.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing

import casadi  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["Result", "BENCHMARKS", "benchmark", "best_rate", "main"]


@dataclass
class Result:
    """One line of results.json (DESIGN.md, Targets)."""

    name: str
    value: float
    unit: str
    peer: str
    peer_value: float | None
    ratio: float | None
    target: str | None


BENCHMARKS: dict[str, Callable[[argparse.Namespace], "Result | list[Result]"]] = {}


def benchmark(name: str):
    """Register ``fn(args) -> Result | list[Result]`` under ``name`` (for ``--only``)."""
    def register(fn):
        BENCHMARKS[name] = fn
        return fn
    return register


def best_rate(work: Callable[[], object], items: int, repeats: int) -> float:
    """Best-of-``repeats`` rate, ``items`` per second, of calling ``work()``."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - start)
    return items / best


# --- force_angle_samples_per_s --------------------------------------------------------------
@benchmark("force_angle")
def force_angle_samples_per_s(args) -> list[Result]:
    """stability.force_angle over many samples, 3 wheels, against a per-sample casadi loop."""
    from symslide.geometry import support_edges, three_wheel
    from symslide.model import compiled, function
    from symslide.stability import force_angle

    points = three_wheel().contact_points
    start, end = support_edges(points)
    rng = np.random.default_rng(0)
    T = 200_000 if args.quick else 2_000_000
    f_r = rng.normal(size=(T, 3)) * [4.0, 4.0, 6.0] + [0.0, 0.0, 12.0]
    m_r = rng.normal(size=(T, 3)) * 0.3

    kernel = compiled.compiled_force_angle()  # compiled (once per machine) before timing
    check = slice(0, 20_000)
    fast = force_angle(points, f_r[check], m_r[check], backend="compiled")
    ref = force_angle(points, f_r[check], m_r[check], backend="numpy")
    np.testing.assert_allclose(fast.measure, ref.measure, rtol=1e-12, atol=1e-12)

    # The peer: a per-sample Python loop calling the derived casadi Function per edge.
    fn = function("edge_measure")
    n_peer = 300 if args.quick else 2_000

    def per_sample_loop():
        alpha = np.empty(n_peer)
        for t in range(n_peer):
            best = np.inf
            for q0, q1 in zip(start, end):
                out = fn(q0, q1, f_r[t], m_r[t])
                best = min(best, float(out[4]))
            alpha[t] = best
        return alpha

    peer = "a per-sample Python loop calling the casadi Function edge_measure per edge"
    peer_rate = best_rate(per_sample_loop, n_peer, args.repeats)
    np.testing.assert_allclose(per_sample_loop(), force_angle(points, f_r[:n_peer], m_r[:n_peer]).alpha,
                               rtol=1e-12, atol=1e-12)

    rate = best_rate(lambda: force_angle(points, f_r, m_r, backend="compiled"), T, args.repeats)
    results = [Result("force_angle_samples_per_s", rate, "samples/s", peer, peer_rate,
                      rate / peer_rate, ">= 5e6 samples/s, 3 wheels, one core")]

    if kernel.isa != "default":  # the baseline-ISA build, as on a machine without AVX2
        baseline = compiled.compiled_force_angle("default")
        rate_b = best_rate(lambda: baseline(start, end, f_r, m_r), T, args.repeats)
        results.append(Result("force_angle_samples_per_s_default_isa", rate_b, "samples/s", peer,
                              peer_rate, rate_b / peer_rate, None))

    T_np = T // 4
    rate_np = best_rate(lambda: force_angle(points, f_r[:T_np], m_r[:T_np], backend="numpy"),
                        T_np, max(1, args.repeats - 2))
    results.append(Result("force_angle_samples_per_s_numpy", rate_np, "samples/s", peer,
                          peer_rate, rate_np / peer_rate, None))
    _notes["force_angle_kernel_isa"] = kernel.isa
    return results


# --- sim_steps_per_s_3wheel, sim_batched_steps_per_s ------------------------------------------
def _sim_scenario():
    """Return the ceiling-push-3wheel plant resting on the ceiling, and its pushing wrench.

    The plant: 3 wheels, compliant 1e3 N/m, 40 N s/m, mu 0.05, dt 1e-3; the wrench: gravity
    compensated plus 10 N along z_B.
    """
    from symslide.sim.scenario import load_scenario

    sc = load_scenario("ceiling-push-3wheel")
    if sc.contact.mode != "compliant" or sc.dt != 1e-3 or sc.geometry.n_wheels != 3:
        raise RuntimeError(f"ceiling-push-3wheel changed: {sc.contact}, dt {sc.dt}")
    return sc


def _push_wrench(plant, x) -> np.ndarray:
    v = plant.vehicle
    f = plant.rotation(x).T @ np.array([0.0, 0.0, v.mass * v.gravity]) + [0.0, 0.0, 10.0]
    return np.concatenate([f, np.zeros(3)])


def _mujoco_raw_rate(sc, x0, wrench, n_steps, repeats, reference_z):
    """Time MuJoCo's own step on the same model and time step.

    Raw ``mujoco.mj_step`` in a loop with ``xfrc_applied`` set every step. The model is
    symslide.sim.mujoco_peer.MujocoPlant's (contact matched to the compliant law) when it is
    there, else a minimal one built here.
    """
    import mujoco

    try:
        from symslide.sim.mujoco_peer import MujocoPlant
    except ImportError:
        MujocoPlant = None
    if MujocoPlant is not None:
        peer = MujocoPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
        m, d = peer.model, peer.data
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "vehicle")

        def load():  # qpos, qvel and xfrc_applied from (x0, wrench): MujocoPlant.step (one step)
            peer.step(x0, wrench, 0)
        model_note = "MujocoPlant's matched model (symslide.sim.mujoco_peer)"
    else:
        m, d, body, load = _minimal_mujoco(sc, x0, wrench)
        model_note = "a minimal equivalent model (free body, three spheres, plane; default contact)"
    load()
    xfrc = d.xfrc_applied[body].copy()

    def loop():
        for _ in range(n_steps):
            d.xfrc_applied[body] = xfrc
            mujoco.mj_step(m, d)

    loop()  # the same trajectory: it must settle where the compiled plant does
    if MujocoPlant is not None and abs(d.qpos[2] - reference_z) > 1e-6:
        raise RuntimeError(f"MuJoCo settles at z = {d.qpos[2]!r}, the compiled plant at {reference_z!r}")
    best = float("inf")
    for _ in range(repeats):
        load()
        start = time.perf_counter()
        loop()
        best = min(best, time.perf_counter() - start)
    return n_steps / best, (f"MuJoCo {mujoco.__version__}, raw mujoco.mj_step loop (xfrc_applied set "
                            f"each step), {model_note}")


def _minimal_mujoco(sc, x0, wrench):
    """Fallback peer: a free body with three sphere geoms on a plane, the wrench as xfrc_applied."""
    import mujoco

    from symslide.sim.plant import rotation

    g, v = sc.geometry, sc.vehicle
    J = v.inertia_entries
    spheres = "\n".join(f'<geom type="sphere" size="{g.wheel_radius}" pos="{" ".join(map(str, c))}" mass="0"/>'
                        for c in g.wheel_centres)
    xml = f"""<mujoco><option timestep="{sc.dt}" gravity="0 0 {-v.gravity}" integrator="Euler" cone="elliptic"/>
<worldbody><geom type="plane" size="0 0 1" pos="{' '.join(map(str, sc.surface.point))}"
 zaxis="{' '.join(map(str, sc.surface.unit_normal))}" friction="{sc.contact.mu_roll} 0 0"/>
<body><freejoint/><inertial pos="0 0 0" mass="{v.mass}" fullinertia="{' '.join(map(str, J))}"/>
{spheres}</body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    R = rotation(x0[3:7])

    def load():
        mujoco.mj_resetData(m, d)
        d.qpos[:] = x0[:7]
        d.qvel[:3], d.qvel[3:] = R @ x0[7:10], x0[10:13]
        d.xfrc_applied[1, :3], d.xfrc_applied[1, 3:] = R @ wrench[:3], R @ wrench[3:]
    return m, d, 1, load


@benchmark("sim_3wheel")
def sim_steps_per_s_3wheel(args) -> list[Result]:
    """Return the compiled 3-wheel plant on the ceiling-push scenario against MuJoCo on the same model."""
    from symslide.sim.compiled_plant import CompiledSpatialPlant
    from symslide.sim.plant import SpatialPlant

    sc = _sim_scenario()
    py = SpatialPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    fast = CompiledSpatialPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)  # built before timing
    x0 = py.resting_state()
    wrench = _push_wrench(py, x0)
    n_steps = 4_000 if args.quick else 20_000

    # Check against the Python plant first (states to 1e-9 relative over the landing transient).
    xp, xc = x0.copy(), x0.copy()
    for k in range(300):
        xp, _ = py.step(xp, wrench, k)
        xc, _ = fast.step(xc, wrench, k)
    np.testing.assert_allclose(xc, xp, rtol=1e-9, atol=1e-11)

    def per_step():  # one Python call per step, full StepInfo each time: MuJoCo's loop shape
        x = x0
        for k in range(n_steps):
            x, _ = fast.step(x, wrench, k)
        return x

    def c_loop():  # the wrench held for every step inside C
        return fast.step_many(x0, wrench, n_steps)[0]

    final = c_loop()
    fast.reset_stats()
    rate = best_rate(per_step, n_steps, args.repeats)
    stats = fast.stats
    rate_c = best_rate(c_loop, n_steps, args.repeats)
    n_py = 100 if args.quick else 400

    def python_plant():
        x = x0
        for k in range(n_py):
            x, _ = py.step(x, wrench, k)

    rate_py = best_rate(python_plant, n_py, max(1, min(3, args.repeats)))
    try:
        peer_rate, peer = _mujoco_raw_rate(sc, x0, wrench, n_steps, args.repeats, float(final[2]))
    except ImportError:
        peer_rate, peer = None, "MuJoCo (not installed: no peer)"
    _notes["sim_3wheel_warm_start_accepted"] = stats["warm_accepted"] / max(1, stats["warm_tried"])
    _notes["sim_3wheel_library"] = str(fast.library)
    ratio = (lambda r: r / peer_rate if peer_rate else None)  # noqa: E731
    target = ">= 1x MuJoCo's rate, same 3-wheel scenario and time step"
    return [
        Result("sim_steps_per_s_3wheel", rate, "steps/s", peer, peer_rate, ratio(rate), target),
        Result("sim_steps_per_s_3wheel_step_many", rate_c, "steps/s", peer, peer_rate, ratio(rate_c), None),
        Result("sim_steps_per_s_3wheel_python", rate_py, "steps/s", peer, peer_rate, ratio(rate_py), None),
    ]


def _allow_cores(n: int) -> set[int]:
    """Let this process run on up to n CPUs again (main() pins it to one); returns the old set."""
    old = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    except OSError:
        pass
    now = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, set(now[:n]))
    return old


@benchmark("sim_batched")
def sim_batched_steps_per_s(args) -> list[Result]:
    """Time a Monte Carlo batch of the 3-wheel plant stepped by BatchedPlant on 2 threads.

    Contact stiffness, damping, friction and push vary per vehicle; the peer is the single-run
    compiled stepper.
    """
    from symslide.sim.compiled_plant import BatchedPlant, CompiledSpatialPlant

    sc = _sim_scenario()
    base = CompiledSpatialPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    B, n_steps = (64, 500) if args.quick else (256, 2000)
    period = 10  # plant steps per controller period
    contact, X0, W = _mc_vehicles(base, B)
    x0 = X0[0]

    old = _allow_cores(2)
    try:
        cores = len(os.sched_getaffinity(0))
        batch = BatchedPlant.from_arrays(base, threads=2, **contact)
        # Check: instance 0 of the batch is a single plant with its parameters, bit for bit.
        single = CompiledSpatialPlant(sc.geometry, sc.vehicle, sc.surface, batch.contact[0], sc.dt)
        Y, _ = batch.run(X0, W, 200)
        y, _ = single.step_many(x0, W[0], 200)
        np.testing.assert_array_equal(Y[0], y)

        def stepped():  # one C call per step for all B vehicles
            X = X0
            for k in range(n_steps):
                X, _ = batch.step(X, W, k)
            return X

        def held():  # one C call for all steps
            return batch.run(X0, W, n_steps)[0]

        def per_period():  # one C call per controller period: 10 plant steps (1 kHz plant, 100 Hz controller)
            X = X0
            for k in range(0, n_steps, period):
                X, _ = batch.run(X, W, period, k)
            return X

        batch.reset_warm_start()
        batch.reset_stats()
        rate = best_rate(stepped, B * n_steps, max(1, args.repeats - 2))
        stats = batch.stats
        batch.reset_warm_start()
        X_stepped = stepped()
        batch.reset_warm_start()
        np.testing.assert_array_equal(per_period(), X_stepped)  # the same steps, bit for bit
        rate_period = best_rate(per_period, B * n_steps, max(1, args.repeats - 2))
        rate_run = best_rate(held, B * n_steps, max(1, args.repeats - 2))
        one = BatchedPlant.from_arrays(base, threads=1, **contact)
        rate_1 = best_rate(lambda: one.run(X0, W, n_steps), B * n_steps, max(1, args.repeats - 2))
        # For context: the same batch with the scenario's nominal contact for every vehicle.
        nominal = BatchedPlant.from_arrays(base, size=B, threads=2)

        def nominal_stepped():
            X = X0
            for k in range(n_steps):
                X, _ = nominal.step(X, W, k)

        rate_nominal = best_rate(nominal_stepped, B * n_steps, max(1, args.repeats - 2))
    finally:
        os.sched_setaffinity(0, old)
    # The peer: the single-run compiled stepper on the same Monte Carlo vehicles (a sample of
    # 32 of them, each its own CompiledSpatialPlant), in its fastest form: the wrench held
    # inside C (step_many), one vehicle after the other, one core.
    sample = np.linspace(0, B - 1, min(B, 32)).astype(int)
    singles = [CompiledSpatialPlant(sc.geometry, sc.vehicle, sc.surface, batch.contact[b], sc.dt) for b in sample]

    def one_by_one():
        for plant, b in zip(singles, sample):
            plant.reset_warm_start()
            plant.step_many(x0, W[b], n_steps)

    peer_rate = best_rate(one_by_one, len(sample) * n_steps, max(1, args.repeats - 2))
    peer = ("the single-run compiled stepper on the same Monte Carlo vehicles (CompiledSpatialPlant."
            "step_many on 32 of them in turn, one core)")
    _notes["sim_batched_cores"] = cores
    _notes["sim_batched_threads"] = 2
    _notes["sim_batched_warm_start_accepted"] = stats["warm_accepted"] / max(1, stats["warm_tried"])
    _notes["sim_batched_lemke_fraction"] = stats["lemke"] / max(1, stats["lcp_steps"])
    _notes["sim_batched_steps_per_period"] = period
    target = ">= 1e6 plant steps/s across a Monte Carlo batch, 2 cores"
    return [
        Result("sim_batched_steps_per_s", rate, "steps/s", peer, peer_rate, rate / peer_rate, target),
        Result("sim_batched_steps_per_s_per_period", rate_period, "steps/s", peer, peer_rate, rate_period / peer_rate,
               None),
        Result("sim_batched_steps_per_s_run", rate_run, "steps/s", peer, peer_rate, rate_run / peer_rate, None),
        Result("sim_batched_steps_per_s_one_thread", rate_1, "steps/s", peer, peer_rate, rate_1 / peer_rate, None),
        Result("sim_batched_steps_per_s_nominal_contact", rate_nominal, "steps/s", peer, peer_rate,
               rate_nominal / peer_rate, None),
    ]


def _mc_vehicles(base, B: int):
    """Return the sim_batched benchmarks' Monte Carlo vehicles.

    Per-vehicle contact fields (for BatchedPlant.from_arrays), the start states (B, 13) and the
    wrenches (B, 6). DESIGN.md's ranges: stiffness 1e3-1e5 N/m per wheel, damping ratio 0.1-1,
    mu 0.04-0.1; a 7-13 N push and +-0.2 N lateral, below the friction limit (pushing, not
    sliding).
    """
    sc = _sim_scenario()
    rng = np.random.default_rng(0)
    stiffness = 10 ** rng.uniform(3, 5, (B, 3))
    zeta = rng.uniform(0.1, 1.0, (B, 1))
    damping = 2 * zeta * np.sqrt(stiffness * sc.vehicle.mass / 3)
    mu_roll, mu_lateral = rng.uniform(0.04, 0.1, B), rng.uniform(0.04, 0.1, B)
    x0 = base.resting_state()
    W = np.tile(_push_wrench(base, x0), (B, 1))
    W[:, 2] += rng.uniform(-3.0, 3.0, B)  # 7-13 N push
    W[:, :2] += rng.uniform(-0.2, 0.2, (B, 2))
    contact = dict(stiffness=stiffness, damping=damping, mu_roll=mu_roll, mu_lateral=mu_lateral)
    return contact, np.tile(x0, (B, 1)), W


_PLANT_DRIVER = r"""/* callgrind driver: ss_batch once per plant step, one thread, as BatchedPlant.step. */
#include <dlfcn.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
typedef int64_t (*batch_fn)(int64_t, int64_t, const double *, const double *, const double *, double *,
                            double *, double *, int64_t *, int64_t, int64_t *, int64_t);
static double *load(const char *path, size_t n) {
  FILE *f = fopen(path, "rb");
  double *a = malloc(n * sizeof(double));
  if (!f || fread(a, sizeof(double), n, f) != n) { fprintf(stderr, "cannot read %s\n", path); exit(1); }
  fclose(f);
  return a;
}
int main(int argc, char **argv) {  /* lib X W P B nx ndof np nmem nout steps avx2 */
  const int B = atoi(argv[5]), nx = atoi(argv[6]), ndof = atoi(argv[7]), np_ = atoi(argv[8]);
  const int nmem = atoi(argv[9]), nout = atoi(argv[10]), steps = atoi(argv[11]), avx2 = atoi(argv[12]);
  void *h = dlopen(argv[1], RTLD_NOW);
  if (!h) { fprintf(stderr, "%s\n", dlerror()); return 1; }
  batch_fn f = (batch_fn)dlsym(h, "ss_batch");
  double *X = load(argv[2], (size_t)B * nx), *W = load(argv[3], (size_t)B * ndof), *P = load(argv[4], (size_t)B * np_);
  double *mem = calloc((size_t)B * nmem, sizeof(double)), *Y = malloc(sizeof(double) * B * nx);
  double *out = malloc(sizeof(double) * B * nout);
  int64_t *status = calloc(2 * (size_t)B, sizeof(int64_t)), stats[16] = {0};
  for (int k = 0; k < steps; ++k) {
    if (f(B, 1, X, W, P, mem, Y, out, status, 1, stats, avx2)) { fprintf(stderr, "step %d failed\n", k); return 2; }
    double *t = X; X = Y; Y = t;
  }
  printf("steps %ld lemke %ld\n", (long)stats[0], (long)stats[4]);
  return 0;
}
"""


@benchmark("sim_batched_instructions")
def sim_batched_instructions(args) -> list[Result]:
    """Count instructions per plant step of the sim_batched benchmark's Monte Carlo batch.

    Callgrind, load-independent: the compiled library driven from C, one ss_batch call per plant step for
    all B vehicles, one thread; counted inside ss_batch only.
    """
    import shutil
    import tempfile

    from symslide.model import compiled
    from symslide.sim.compiled_plant import BatchedPlant, CompiledSpatialPlant

    valgrind = shutil.which("valgrind")
    if valgrind is None or not compiled.compiler_available():
        raise RuntimeError("sim_batched_instructions needs valgrind and a C compiler")
    sc = _sim_scenario()
    base = CompiledSpatialPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    B, n_steps = (64, 200) if args.quick else (256, 2000)
    contact, X0, W = _mc_vehicles(base, B)
    batch = BatchedPlant.from_arrays(base, threads=1, **contact)
    m = batch._model
    # Check the driver's loop against BatchedPlant.step first (bit for bit).
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for name, a in (("X", X0), ("W", W), ("P", batch._params)):
            np.ascontiguousarray(a, dtype=np.float64).tofile(d / f"{name}.bin")
        (d / "driver.c").write_text(_PLANT_DRIVER)
        cc = compiled.compiler_command()
        subprocess.run([*cc, "-O2", "-o", str(d / "driver"), str(d / "driver.c"), "-ldl"], check=True)
        avx2 = int(batch.isa == "avx2")
        argv = [str(d / "driver"), str(m.path), *(str(d / f"{n}.bin") for n in "XWP"),
                *(str(v) for v in (B, m.n_x, m.n_dof, m.n_p, m.n_mem, m.n_out, n_steps, avx2))]
        out = d / "callgrind.out"
        proc = subprocess.run([valgrind, "--tool=callgrind", f"--callgrind-out-file={out}",
                               "--toggle-collect=ss_batch", *argv], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"callgrind failed: {proc.stderr[-2000:]}")
        collected = [ln for ln in proc.stderr.splitlines() if "Collected" in ln]
        instructions = int(collected[-1].split(":")[-1].replace(",", "").strip())
        lemke = int(proc.stdout.split()[3])
    X = X0
    for k in range(n_steps):
        X, _ = batch.step(X, W, k)
    if batch.stats["lemke"] != lemke:
        raise RuntimeError(f"the driver's run differs from BatchedPlant.step: {lemke} vs "
                           f"{batch.stats['lemke']} Lemke calls")
    per_step = instructions / (B * n_steps)
    _notes["sim_batched_instructions_steps"] = B * n_steps
    _notes["sim_batched_instructions_lemke_fraction"] = lemke / (B * n_steps)
    return [Result("sim_batched_instructions_per_step", per_step, "instructions/step", "—", None, None, None)]


# --- controller_instructions_per_step, controller_speedup_vs_python ---------------------------
def _closed_loop_scenario(seed: int = 0):
    """ceiling-push-3wheel with the identified uncertainty replayed and 10 % pressure noise."""
    sc = _sim_scenario()
    return sc.replace(uncertainty={"source": "identified", "log": "embedded", "kind": "series"},
                      sensors={"pressure_noise": 0.10}, scenario={"seed": int(seed)})


def _mujoco_rollout_rate(sc, B: int, n_steps: int, threads: int, repeats: int) -> tuple[float, str]:
    """Time mujoco.rollout stepping the matched 3-wheel model open loop.

    The pushing wrench as xfrc_applied; B rollouts of n_steps on ``threads`` MjData.
    """
    import mujoco
    from mujoco import rollout

    from symslide.sim.mujoco_peer import MujocoPlant
    from symslide.sim.plant import SpatialPlant

    py = SpatialPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    x0 = py.resting_state()
    peer = MujocoPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
    peer.step(x0, _push_wrench(py, x0), 0)  # loads qpos, qvel and xfrc_applied
    m = peer.model
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, peer.data, state, spec)
    xspec = mujoco.mjtState.mjSTATE_XFRC_APPLIED
    xfrc = np.zeros(mujoco.mj_stateSize(m, xspec))
    mujoco.mj_getState(m, peer.data, xfrc, xspec)
    initial = np.tile(state, (B, 1))
    control = np.tile(xfrc, (B, 1, 1))
    datas = [mujoco.MjData(m) for _ in range(threads)]
    out = np.zeros((B, n_steps, state.size))
    work = lambda: rollout.rollout(m, datas, initial, control, control_spec=xspec, nstep=n_steps,  # noqa: E731
                                   state=out, persistent_pool=True)
    work()
    rate = best_rate(work, B * n_steps, repeats)
    return rate, (f"mujoco.rollout (MuJoCo {mujoco.__version__}), {threads} threads, the matched 3-wheel model "
                  "of symslide.sim.mujoco_peer open loop (pushing wrench as xfrc_applied), no controller or sensors")


@benchmark("closed_loop")
def closed_loop_steps_per_s(args) -> list[Result]:
    """Time the compiled closed loop batched on 2 threads.

    The loop: plant, low level, sensors, observer, generated C controller, on
    ceiling-push-3wheel with the identified uncertainty and 10 % pressure noise; peers in the
    same run: the Python closed loop and mujoco.rollout on the same model.
    """
    from symslide.loop import CompiledLoop
    from symslide.loop.python import simulate

    B, duration = (32, 2.0) if args.quick else (128, 8.0)
    scenarios = [_closed_loop_scenario(seed) for seed in range(B)]
    old = _allow_cores(2)
    try:
        threads = min(2, len(os.sched_getaffinity(0)))
        CompiledLoop(scenarios[:2], duration=0.1).run()  # builds (or loads) the library
        n_steps = int(round(duration / scenarios[0].dt))
        start = time.perf_counter()
        loop = CompiledLoop(scenarios, duration=duration, threads=threads)  # scenarios -> parameters
        setup = (time.perf_counter() - start) / B
        # The loop: every block stepped in C, per-instance arrays out (run(results=False)); and
        # the same with each instance's log and summary made in Python (run()).
        rate = best_rate(lambda: loop.run(results=False), B * n_steps, max(1, min(3, args.repeats)))
        rate_logs = best_rate(loop.run, B * n_steps, max(1, min(3, args.repeats)))
        n_py = 300 if args.quick else 1000
        rate_py = best_rate(lambda: simulate(scenarios[0], duration=n_py * scenarios[0].dt), n_py, 1)
        try:
            peer_rate, peer = _mujoco_rollout_rate(scenarios[0], B, n_steps, threads, max(1, min(3, args.repeats)))
        except ImportError:
            peer_rate, peer = None, "mujoco.rollout (MuJoCo not installed: no peer)"
    finally:
        os.sched_setaffinity(0, old)
    _notes["closed_loop_batch"] = f"{B} instances x {duration} s (seeds 0..{B - 1}), {threads} threads"
    _notes["closed_loop_setup_ms_per_instance"] = 1e3 * setup
    return [
        Result("closed_loop_steps_per_s", rate, "steps/s", "the Python closed loop (loop.python.simulate)", rate_py,
               rate / rate_py, ">= 1e6 plant steps/s, 2 cores, batched"),
        Result("closed_loop_vs_mujoco_rollout", rate / peer_rate if peer_rate else float("nan"), "x", peer,
               peer_rate, rate / peer_rate if peer_rate else None,
               ">= 1 (our loop with controller and sensors vs MuJoCo's plant)"),
        Result("closed_loop_steps_per_s_with_logs", rate_logs, "steps/s",
               "the Python closed loop (loop.python.simulate)", rate_py, rate_logs / rate_py, None),
    ]


@benchmark("monte_carlo")
def monte_carlo_seconds_1000(args) -> list[Result]:
    """Time 1000 certificate samples of 10 s each, end to end from sampling to verdicts.

    The tune command's Monte Carlo on the compiled loop: sampled models of the identified sets,
    the paper's k_n = 0.5.
    """
    from symslide.synthesis.certify import MonteCarlo
    from symslide.synthesis.sets import UncertaintySets

    runs = 100 if args.quick else 1000
    old = _allow_cores(2)
    try:
        sets = UncertaintySets.identified()
        mc = MonteCarlo(sets, runs=runs, duration=10.0, progress=False)
        mc.verdicts({"k_n": 0.5, "tau_max": 5.0}, runs=8)  # the library, built or loaded
        start = time.perf_counter()
        report = mc.verdicts({"k_n": 0.5, "tau_max": 5.0})
        seconds = time.perf_counter() - start
    finally:
        os.sched_setaffinity(0, old)
    _notes["monte_carlo_violation_rate"] = report["violation_rate"]
    scale = 1000 / runs
    return [Result("monte_carlo_seconds_1000", seconds * scale, "s", "", None, None,
                   "< 60 s for 1000 samples of 10 s, sampling to verdicts")]


@benchmark("controller")
def controller_cost(args) -> list[Result]:
    """Measure the generated C controller (symslide codegen) per step.

    Callgrind instructions per step, and time per step against the Python reference block, on
    measurements recorded in the paper-3wheel closed loop (approach, touchdown, push: every
    mode). Checked against the Python block first.
    """
    from symslide.codegen import cost, layout
    from symslide.codegen.bindings import load_library
    from symslide.codegen.reference import python_controller_step
    from symslide.codegen.verify import compare_outputs
    from symslide.control import NormalForceController

    meas = cost.recorded_measurements("paper-3wheel", duration=2.0 if args.quick else 4.0, count=256)
    lib = load_library()
    params = layout.default_params(3)
    state = lib.new_state()
    lib.init(state, params)
    integral = np.zeros(len(meas))
    py = python_controller_step(NormalForceController(layout._default_geometry(3)), params, meas, integral)
    check = compare_outputs(lib.step_many(state, meas, integral), py)
    if check["max_abs_error"] > 1e-12 or check["mode_mismatches"]:
        raise RuntimeError(f"generated controller differs from the Python block: {check}")
    counted = cost.instructions_per_step(meas, 3, repeats=5 if args.quick else 20)
    extra = [cost.instructions_per_step(meas, n, repeats=5)
             for n in (2, 6)] if not args.quick else []
    timing = cost.seconds_per_step(meas, 3, repeats=args.repeats, library=lib)
    _notes["controller_compiler_flags"] = counted["compiler_flags"]
    _notes["controller_instructions_calls"] = counted["calls"]
    ns_c, ns_py = timing["c_seconds_per_step"] * 1e9, timing["python_seconds_per_step"] * 1e9
    peer = "the Python reference controller (symslide.control.NormalForceController, casadi Function call)"
    results = [
        Result("controller_instructions_per_step", counted["instructions_per_step"], "instructions/step", "-",
               None, None, "<= 2000 instructions per control step (callgrind)"),
        Result("controller_speedup_vs_python", timing["speedup"], "x", peer, ns_py, timing["speedup"], ">= 100x"),
        Result("controller_ns_per_step_c", ns_c, "ns/step", peer, ns_py, ns_py / ns_c, None),
    ]
    for n, r in zip((2, 6), extra):
        # same recorded 3-wheel rows: the planar law reads wheels 1-2, the 6-wheel law sees three unloaded wheels
        results.append(Result(f"controller_instructions_per_step_{'planar' if n == 2 else f'{n}wheel'}",
                              r["instructions_per_step"], "instructions/step", "-", None, None, None))
    return results


# --- synthesis_seconds_3wheel -------------------------------------------------------------------
@benchmark("synthesis")
def synthesis_seconds(args) -> list[Result]:
    """Time `symslide tune`'s synthesis (no Monte Carlo): the wall time of RobustTuner.fit.

    1000 sampled models of the identified sets, 3 wheels, both pressure-filter candidates,
    sequential re-linearization.
    """
    from symslide.synthesis import RobustTuner, UncertaintySets

    sets = UncertaintySets.identified()
    n = 200 if args.quick else 1000
    cpu = time.process_time()
    tuner = RobustTuner(sets=sets, n_scenarios=n).fit()
    cpu = time.process_time() - cpu
    # The command as a user runs it (import, identification of the sets, synthesis, python-control
    # analysis, stability map, JSON), without the Monte Carlo, which says its own time.
    with tempfile.TemporaryDirectory() as tmp:
        wall = time.perf_counter()
        subprocess.run([sys.executable, "-m", "symslide.cli", "tune", "--monte-carlo", "0", "--scenarios", str(n),
                        "--json", str(Path(tmp) / "tune.json"), "--quiet"], check=True)
        wall = time.perf_counter() - wall
    _notes["synthesis"] = {"scenarios": n, "k_n": tuner.k_n_, "tau_max": tuner.tau_max_,
                           "worst_case_margin": tuner.worst_case_margin_, "filters": list(tuner.filters),
                           "fit_cpu_seconds": cpu}
    target = "< 60 s over >= 1000 uncertainty scenarios"
    return [Result("synthesis_seconds_3wheel", tuner.seconds_, "s", "-", None, None, target),
            Result("tune_command_seconds_3wheel", wall, "s", "-", None, None, target)]


# --- pipeline_seconds_clean -------------------------------------------------------------------
_PIPELINE_KERNELS = """
import numpy as np
from symslide.geometry import preset
from symslide.sim.compiled_plant import CompiledSpatialPlant
from symslide.sim.scenario import load_scenario
from symslide.stability import force_angle

pts = preset("3-wheel").contact_points
force_angle(pts, np.array([[0.0, 0.0, 10.0]]), np.zeros((1, 3)), backend="compiled")
sc = load_scenario("ceiling-push-3wheel")
CompiledSpatialPlant(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)
"""


@benchmark("pipeline")
def pipeline_seconds_clean(args) -> list[Result]:
    """Derive, generate and compile from a clean tree: a fresh clone of HEAD and an empty kernel cache.

    Steps, each a subprocess on the clone: ``symslide derive`` (every sympy derivation to the
    casadi Functions, numpy modules and Markdown), ``python codegen/generate.py`` (the C
    controller, then ``make all check``: its build and C tests), and the compiled hot paths (the
    force-angle kernel and the 3-wheel plant step). The clone's derived artifacts must come out
    byte-identical to the committed ones (``git status`` clean), or the benchmark fails.
    """
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="symslide-pipeline-"))
    try:
        tree, cache, out = tmp / "tree", tmp / "cache", tmp / "controller"
        subprocess.run(["git", "clone", "-q", str(REPO), str(tree)], check=True)
        env = {**os.environ, "SYMSLIDE_CACHE": str(cache), "PYTHONPATH": str(tree)}
        steps = {"derive": [sys.executable, "-m", "symslide.cli", "derive"],
                 "generate_and_build_controller": [sys.executable, "codegen/generate.py", str(out)],
                 "compile_kernels": [sys.executable, "-c", _PIPELINE_KERNELS]}
        seconds = {}
        for name, cmd in steps.items():
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
            seconds[name] = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"pipeline step {name} ({' '.join(cmd)}) failed:\n{proc.stdout[-2000:]}"
                                   f"\n{proc.stderr[-2000:]}")
        changed = subprocess.run(["git", "status", "--porcelain"], cwd=tree, capture_output=True, text=True).stdout
        if changed.strip():
            raise RuntimeError(f"derive on a clean clone changed committed artifacts:\n{changed}")
        _notes["pipeline_steps_s"] = {k: round(v, 2) for k, v in seconds.items()}
        return [Result("pipeline_seconds_clean", sum(seconds.values()), "s", "-", None, None,
                       "< 60 s to derive, generate and compile from a clean tree")]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# --- discrepancy_false_positives ---------------------------------------------------------------
@benchmark("discrepancy_false_positives")
def discrepancy_false_positives(args) -> list[Result]:
    """How often the discrepancy workflow names anything on noise-only MuJoCo logs (issue 20, item 5).

    Seeds 0..9 (0..3 with ``--quick``) of the corpus scenario
    (:func:`symslide.sim.mujoco_peer.corpus_scenario`: MuJoCo, impedance baseline, 10 % pressure
    noise, ideal low level, the board left out of the metadata), each fitted with the whole
    library and the defaults, as ``symslide discrepancy`` fits a log; the rate is the fraction of
    seeds with at least one named effect.
    """
    from symslide.discrepancy import Discrepancy
    from symslide.io import read_log, write_log
    from symslide.loop.python import simulate
    from symslide.sim.mujoco_peer import corpus_scenario
    from symslide.sim.scenario import scenario_from_dict

    seeds = range(4 if args.quick else 10)
    named: dict[int, list[str]] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            result = simulate(scenario_from_dict(corpus_scenario(seed)), plant="mujoco")
            result.log.meta.pop("contact", None)
            path = Path(tmp) / f"noise-{seed}.csv"
            write_log(result.log, path)
            d = Discrepancy().fit(read_log(path))
            named[seed] = [e.name for e in d.effects_]
    rate = sum(bool(v) for v in named.values()) / len(named)
    _notes["discrepancy_false_positives"] = {"candidates": "the whole library", "named_per_seed": named,
                                             "seconds": round(time.perf_counter() - t0, 1)}
    return [Result("discrepancy_false_positive_rate", rate, "1", "-", None, None,
                   "<= 0.1 of >= 10 noise-only MuJoCo logs name anything")]


# --- machine and commit ---------------------------------------------------------------------
_notes: dict[str, object] = {}


def _run(cmd: list[str]) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def commit() -> str:
    """HEAD's hash, with ``-dirty`` when the working tree has uncommitted changes."""
    head = _run(["git", "rev-parse", "HEAD"]) or "unknown"
    return head + ("-dirty" if _run(["git", "status", "--porcelain", "--untracked-files=no"]) else "")


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    from symslide.model import compiled

    cc = compiled.compiler_command()
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_used": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "casadi": casadi.__version__,
        "compiler": (_run([*cc, "--version"]).splitlines() or ["none"])[0],
        "cflags": " ".join(compiled.CFLAGS),
    }
    info.update(_notes)
    return info


def _pin_one_cpu() -> None:
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", choices=sorted(BENCHMARKS),
                        help="run only this benchmark (repeatable)")
    parser.add_argument("--quick", action="store_true", help="smaller problems (a smoke run)")
    parser.add_argument("--repeats", type=int, default=5, help="best of this many (default 5)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results.json")
    args = parser.parse_args(argv)
    _pin_one_cpu()
    results: list[Result] = []
    for name in args.only or BENCHMARKS:
        out = BENCHMARKS[name](args)
        results.extend(out if isinstance(out, list) else [out])
    doc = {"commit": commit(), "machine": machine(), "results": [asdict(r) for r in results]}
    if args.only and args.out.exists():
        # A partial run updates its rows in the file and keeps the others, each row saying the
        # commit and machine notes it was measured on.
        old = json.loads(args.out.read_text())
        mine = {r["name"] for r in doc["results"]}
        for r in doc["results"]:
            r["commit"] = doc["commit"]
        kept = [r for r in old.get("results", []) if r["name"] not in mine]
        for r in kept:
            r.setdefault("commit", old.get("commit"))
        notes = {**old.get("machine", {}), **doc["machine"]}
        doc = {"commit": doc["commit"], "machine": notes, "results": kept + doc["results"],
               "partial_runs": old.get("partial_runs", []) + [{"commit": doc["commit"], "only": sorted(args.only)}]}
    from symslide.output import write_json

    write_json(args.out, doc)  # symslide's one JSON writer: strict, atomic
    width = max(len(r.name) for r in results) if results else 0
    for r in results:
        ratio = f"{r.ratio:,.0f}x peer" if r.ratio is not None else ""
        print(f"{r.name:<{width}}  {r.value:12.4g} {r.unit:<10} {ratio:>14}  target {r.target or '-'}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
