"""The closed loop compiled to C, a batch of independent scenarios stepped across threads.

Every block of :func:`symslide.loop.python.simulate` in C, a batch of
independent scenarios stepped across threads.

One library per (model kind, number of wheels, friction directions), built once per machine and
cached: the plant's step (:mod:`symslide.sim.compiled_plant`), casadi's C of the derived
kinematics, rigid body (the momentum observer) and impedance law, the generated C controller of
``symslide codegen`` (its own files, compiled into the library), and ``csrc/closed_loop.c``.
Everything a scenario sets is a run-time parameter of its instance: vehicle, surface, contact,
geometry, gains and limits, actuator lag, delay and saturation, sensor parameters and seeds,
the uncertainty (constant, series or the bounded random walk's grid), the initial state and
the reference. The sensors draw the counter-based noise of :mod:`symslide.sim.noise`, so a
seeded run is the run of the Python backend, to round-off.

Results come back as :class:`~symslide.loop.python.SimulationResult` per scenario (the log
format and the same summary); a failing instance ends with its error (step, state, problem data)
and does not stop the others.
"""

from __future__ import annotations

import ctypes
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import model
from ..codegen import generator, layout
from ..codegen.bindings import c_unpack
from ..sim.compiled_plant import MAX_WHEELS, PlantKernel
from ..sim.noise import CounterNormal
from ..sim.plant import PlanarPlant, SpatialPlant
from ..sim.reference import surface_frame
from ..sim.scenario import Scenario, ScenarioError
from ..vocabulary import quaternion_from_rotation
from .python import SimulationResult, build_plant_side, initial_state, log_rows, make_result

__all__ = ["CompiledLoop", "Replay", "simulate_batch", "MAX_DELAY_STEPS", "MAX_SLIDE_SEGMENTS"]

CSRC = Path(__file__).resolve().parent / "csrc"
MAX_DELAY_STEPS = 64  #: the C delay lines' length (actuator and pressure delays, plant steps)
MAX_SLIDE_SEGMENTS = 8  #: slide axes one after the other in a reference
CONTROLLER_KINDS = {"normal-force": 0, "generated-c": 0, "impedance": 1}
#: The generated controller's plausibility limits and output force saturation in the loop: off
#: (the Python controllers have none, and the backends must agree in every regime, a diverging
#: one included); what the C shell still flags (a non-finite input) is counted in the summary's
#: ``controller_fault_ticks``, as the Python backend counts its controller's fault flag.
NO_CLAMP = {k: 1e300 for k in ("force_max", "position_max", "velocity_max", "acceleration_max", "omega_max",
                               "quaternion_max", "wrench_max", "pressure_max", "force_ref_max")}
_LOCK = threading.RLock()
_KERNELS: dict[tuple, "_LoopKernel"] = {}


def _offsets(fields) -> tuple[dict[str, int], int]:
    """Name -> offset of consecutive (name, size) fields, and the total size."""
    out, off = {}, 0
    for name, size in fields:
        out[name] = off
        off += size
    return out, off


def _record(n_wheels: int) -> list[tuple[str, int]]:
    """Return the columns of a log row the C loop records at each controller tick (CL_R_*)."""
    n = n_wheels
    return [("T", 1), ("POS", 3), ("QUAT", 4), ("VEL", 3), ("OMEGA", 3), ("CMD", 6), ("EST", 6), ("FT", 6),
            ("FN", n), ("TRUEFN", n), ("GAP", n), ("REF", 9), ("FZ", 1), ("MASK", 1), ("MODE", 1)]


def _fields(n_wheels: int, n_ctrl: int, n_p: int) -> list[tuple[str, int]]:
    n = n_wheels
    return [("EVERY", 1), ("CTRL", 1), ("DT", 1),
            ("START", 3), ("ZB", 3), ("TRAVEL", 1), ("APPROACH", 1), ("APPROACH2", 1), ("PUSH_START", 1),
            ("PUSH_FORCE", 1), ("SLIDE_START", 1), ("SLIDE_END", 1), ("CYCLES", 1), ("PER_AXIS", 1), ("AMP", 1),
            ("W", 1), ("W2", 1), ("AXES", 3 * MAX_SLIDE_SEGMENTS), ("QREF", 4), ("CTRLP", n_ctrl),
            ("A_A", 6), ("A_LO", 6), ("A_HI", 6), ("A_DELAY", 1),
            ("U_KIND", 1), ("U_CONST", 6), ("U_MASK", 6), ("U_SCALE", 6), ("U_TAB", 1), ("U_LEN", 1),
            ("U_PERIOD", 1), ("U_OUTSIDE", 1),
            ("P_GAIN", n), ("P_BIAS", n), ("P_FRAC", n), ("P_FLOOR", n), ("P_A", n), ("P_DELAY", 1), ("P_KEY", 2),
            ("FT_OFFSET", 1), ("FT_BIAS", 6), ("FT_NOISE", 6), ("FT_KEY", 2),
            ("OBS_KD", 1), ("OBS_BIAS", 6), ("OBS_NOISE", 6), ("OBS_KEY", 2), ("OBS_VEH", 11),
            ("REF_KIND", 1), ("REF_TAB", 1), ("REF_LEN", 1), ("W_SCALE", 6), ("W_BIAS", 6), ("T0", 1),
            ("PLANT", n_p)]


def _c_unpack_params() -> str:
    """``cl_symslide_params``: the controller's flat parameters (``layout.PARAMS``) into its struct."""
    body = c_unpack(layout.PARAMS, "p", "flat", to_int="(int)")
    return (f"static int cl_symslide_params(const double *flat, symslide_params_t *p) {{\n"
            f"  int i;\n  memset(p, 0, sizeof *p);\n{body}\n  return 0;\n}}\n")


class _LoopKernel(PlantKernel):
    """The plant kernel extended by the closed loop (one per kind, wheels and K)."""

    stem = "loop"

    def __init__(self, plant, k_fixed: int):
        self.n_ctrl = layout.flat_size(layout.PARAMS)
        self._wheels = plant.geometry.n_wheels
        self._planar = isinstance(plant, PlanarPlant)
        super().__init__(plant, k_fixed)
        self.Q, self.n_q = _offsets(_fields(self.n_wheels, self.n_ctrl, self.n_p))
        vp, i64 = ctypes.c_void_p, ctypes.c_int64
        lib = self.lib
        lib.cl_init.argtypes, lib.cl_init.restype = [i64, vp, i64, vp, vp, vp], i64
        lib.cl_run.argtypes, lib.cl_run.restype = [i64, i64, vp, i64, vp, vp, vp, i64, i64, vp, i64], i64
        lib.cl_read.argtypes, lib.cl_read.restype = [i64, vp, vp, vp, vp, vp, vp], None
        lib.cl_error_string.argtypes, lib.cl_error_string.restype = [i64], ctypes.c_char_p
        sizes = np.zeros(4, np.int64)
        lib.cl_layout.argtypes, lib.cl_layout.restype = [vp], i64
        lib.cl_layout(sizes.ctypes.data)
        self.state_bytes, self.n_rec = int(sizes[0]), int(sizes[1])
        if int(sizes[2]) != MAX_DELAY_STEPS or int(sizes[3]) != self.n_q:
            raise RuntimeError(f"compiled loop {self.path}: layout {sizes.tolist()} disagrees with the generator")

    def extra_functions(self, plant) -> list:
        kind = "planar" if isinstance(plant, PlanarPlant) else "spatial"
        return [model.function("kinematics_spatial"), model.function(f"rigid_body_{kind}"),
                model.function(f"impedance_controller_{kind}")]

    def tail(self, plant) -> str:
        kind = "planar" if isinstance(plant, PlanarPlant) else "spatial"
        n_p = self.P["ENV"] + plant.n_env
        q, n_q = _offsets(_fields(plant.geometry.n_wheels, layout.flat_size(layout.PARAMS), n_p))
        r, n_rec = _offsets(_record(plant.geometry.n_wheels))
        defs = "\n".join([*(f"#define CL_Q_{k} {v}" for k, v in q.items()), f"#define CL_NQ {n_q}",
                          *(f"#define CL_R_{k} {v}" for k, v in r.items()), f"#define CL_NREC {n_rec}",
                          "#define SS_KINFULL kinematics_spatial",
                          f"#define SS_RB rigid_body_{kind}", f"#define SS_IMP impedance_controller_{kind}"])
        source = (CSRC / "closed_loop.c").read_text().replace("#define CL_MAXD 64",
                                                              f"#define CL_MAXD {MAX_DELAY_STEPS}")
        return ("\n/* ---- the closed loop (symslide/loop/csrc/closed_loop.c) ---- */\n" + defs + "\n"
                + source + "\n" + _c_unpack_params())

    def extra_sources(self) -> dict[str, str]:
        files = generator.render((2,) if self._planar else (self._wheels,))
        return {k: files[k] for k in ("symslide_controller.h", "symslide_controller.c", "symslide_controller_gen.c")}


def _template(sc: Scenario):
    cls = PlanarPlant if sc.model == "planar" else SpatialPlant
    return cls(sc.geometry, sc.vehicle, sc.surface, sc.contact, sc.dt)


def kernel_key(sc: Scenario) -> tuple:
    """Return the compiled library a scenario runs on: (model kind, wheels, friction directions)."""
    k = 2 if sc.model == "planar" else int(sc.contact.friction_directions)
    return sc.model, sc.geometry.n_wheels, k


def _kernel(sc: Scenario) -> _LoopKernel:
    key = kernel_key(sc)
    with _LOCK:
        kern = _KERNELS.get(key)
        if kern is None:
            if sc.geometry.n_wheels > MAX_WHEELS:
                raise ScenarioError(f"{sc.source}: geometry: the compiled loop supports up to {MAX_WHEELS} "
                                    f"wheels, got {sc.geometry.n_wheels}")
            kern = _KERNELS[key] = _LoopKernel(_template(sc), key[2])
        return kern


def _key_pair(key: int) -> list[float]:
    return [float(key >> 32), float(key & 0xFFFFFFFF)]


@dataclass
class _Instance:
    scenario: Scenario
    q: np.ndarray
    x0: np.ndarray
    table: dict
    n_steps: int
    every: int
    controller: str
    rate_hz: float
    reference: np.ndarray | None = None


@dataclass
class Replay:
    """An instance driven by a logged reference instead of its scenario's.

    The discrepancy workflow's closed-loop replay.

    Parameters
    ----------
    reference : (T, 10) array
        Per controller tick: the position (3, W), velocity (3), acceleration (3) references and
        the push force along z_B; the last row is held after T ticks.
    ref_quaternion : (4,) array
        The attitude reference B -> W (w, x, y, z).
    x0 : array
        The initial plant state.
    t0 : float
        Added to the recorded times (the log's first time stamp).
    wrench_scale, wrench_bias : (6,) arrays
        The wrench acting on the plant is (produced - uncertainty) * scale + bias (a force
        production error the low level has no block for).
    """

    reference: np.ndarray
    ref_quaternion: np.ndarray
    x0: np.ndarray
    t0: float = 0.0
    wrench_scale: np.ndarray | None = None
    wrench_bias: np.ndarray | None = None

    def apply(self, inst: "_Instance", kern: "_LoopKernel") -> None:
        """Write the replay into the instance's parameter vector (reference table, start state, scaling).

        Raises
        ------
        ValueError
            When the reference table or the start state is malformed.
        """
        Q, q = kern.Q, inst.q
        ref = np.ascontiguousarray(self.reference, dtype=float)
        if ref.ndim != 2 or ref.shape[1] != 10 or len(ref) == 0 or not np.all(np.isfinite(ref)):
            raise ValueError(f"Replay.reference: expected a finite (T, 10) array, got shape {ref.shape}")
        x0 = np.asarray(self.x0, dtype=float)
        if x0.shape != (kern.n_x,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"Replay.x0: expected {kern.n_x} finite numbers, got shape {x0.shape}")
        inst.reference, inst.x0 = ref, x0
        q[Q["REF_KIND"]], q[Q["T0"]] = 1.0, float(self.t0)
        q[Q["QREF"]:Q["QREF"] + 4] = np.asarray(self.ref_quaternion, dtype=float)
        for name, value, default in (("W_SCALE", self.wrench_scale, 1.0), ("W_BIAS", self.wrench_bias, 0.0)):
            v = np.full(6, default) if value is None else np.asarray(value, dtype=float)
            if v.shape != (6,) or not np.all(np.isfinite(v)):
                raise ValueError(f"Replay.{name.lower()}: expected 6 finite numbers, got {value!r}")
            q[Q[name]:Q[name] + 6] = v


def _instance(sc: Scenario, kern: _LoopKernel, duration: float) -> _Instance:
    """Return a scenario as its instance's parameter vector (validated by the Python blocks it builds)."""
    where = sc.source or sc.name
    if sc.controller not in CONTROLLER_KINDS:
        raise ScenarioError(f"{where}: controller.name: the compiled loop runs {sorted(CONTROLLER_KINDS)}, "
                            f"got {sc.controller!r}")
    if not sc.controller_rate_hz > 0:
        raise ScenarioError(f"{where}: controller.rate_hz: must be > 0, got {sc.controller_rate_hz!r}")
    lowlevel, pressure, ft, obs = build_plant_side(sc)  # the controller runs in C: no Python block for it
    for block in (pressure, ft, obs):
        if not isinstance(block.noise_stream, CounterNormal):
            raise ValueError(f"{type(block).__name__}.rng: a numpy Generator cannot be drawn in C; give a seed")
    rate_hz = float(sc.controller_rate_hz)
    Q, q = kern.Q, np.zeros(kern.n_q)
    dt = sc.dt
    n_steps = int(round(duration / dt))
    every = int(round(1.0 / (rate_hz * dt)))
    q[Q["EVERY"]], q[Q["CTRL"]], q[Q["DT"]] = every, CONTROLLER_KINDS[sc.controller], dt
    # The reference (PushSlideReference), its constants as it computes them.
    r = sc.reference
    frame = surface_frame(r.surface_normal)
    z_b = frame[:, 2]
    w = 2 * np.pi / r.period
    if len(r.slide_axes) > MAX_SLIDE_SEGMENTS:
        raise ScenarioError(f"{where}: reference.slide_axes: the compiled loop takes up to {MAX_SLIDE_SEGMENTS}")
    q[Q["START"]:Q["START"] + 3] = r.contact_position() - z_b * r.standoff
    q[Q["ZB"]:Q["ZB"] + 3] = z_b
    q[Q["TRAVEL"]] = r.standoff + r.press_depth
    q[Q["APPROACH"]], q[Q["APPROACH2"]] = r.approach_time, r.approach_time ** 2
    q[Q["PUSH_START"]], q[Q["PUSH_FORCE"]] = r.push_start, r.push_force
    q[Q["SLIDE_START"]], q[Q["SLIDE_END"]], q[Q["CYCLES"]] = r.slide_start, r.slide_end, r.cycles
    q[Q["PER_AXIS"]], q[Q["AMP"]], q[Q["W"]], q[Q["W2"]] = r.cycles * r.period, r.a_max / w ** 2, w, w ** 2
    for i, axis in enumerate(r.slide_axes):
        q[Q["AXES"] + 3 * i:Q["AXES"] + 3 * i + 3] = frame[:, 0 if axis == "x" else 1]
    q[Q["QREF"]:Q["QREF"] + 4] = quaternion_from_rotation(r.attitude())
    q[Q["CTRLP"]:Q["CTRLP"] + kern.n_ctrl] = layout.pack_params(
        layout.params_from(sc.geometry, sc.vehicle, sc.gains, rate_hz, **NO_CLAMP))
    # The low-level system.
    act = lowlevel.actuator
    if act.delay_steps > MAX_DELAY_STEPS:
        raise ScenarioError(f"{where}: actuator.delay_steps: the compiled loop takes up to {MAX_DELAY_STEPS}")
    q[Q["A_A"]:Q["A_A"] + 6] = act.lag_coefficient
    q[Q["A_LO"]:Q["A_LO"] + 6], q[Q["A_HI"]:Q["A_HI"] + 6] = act.lower, act.upper
    q[Q["A_DELAY"]] = act.delay_steps
    table = lowlevel.uncertainty.as_table(duration)
    q[Q["U_KIND"]] = table["kind"]
    if table["kind"] == 0:
        q[Q["U_CONST"]:Q["U_CONST"] + 6] = table["values"]
    q[Q["U_MASK"]:Q["U_MASK"] + 6], q[Q["U_SCALE"]:Q["U_SCALE"] + 6] = table["mask"], table["factor"]
    q[Q["U_PERIOD"]], q[Q["U_OUTSIDE"]] = table["period"], table["outside"]
    q[Q["W_SCALE"]:Q["W_SCALE"] + 6] = 1.0
    # Sensors.
    n = sc.geometry.n_wheels
    p = pressure
    if p.delay_steps > MAX_DELAY_STEPS:
        raise ScenarioError(f"{where}: sensors.pressure_delay_steps: the compiled loop takes up to {MAX_DELAY_STEPS}")
    for name, value in (("P_GAIN", p.gain), ("P_BIAS", p.bias), ("P_FRAC", p.noise_fraction),
                        ("P_FLOOR", p.noise_floor), ("P_A", p.filter_coefficient)):
        q[Q[name]:Q[name] + n] = value
    q[Q["P_DELAY"]] = p.delay_steps
    q[Q["P_KEY"]:Q["P_KEY"] + 2] = _key_pair(p.noise_stream.key)
    q[Q["FT_OFFSET"]] = ft.ft_offset
    q[Q["FT_BIAS"]:Q["FT_BIAS"] + 6], q[Q["FT_NOISE"]:Q["FT_NOISE"] + 6] = ft.bias, ft.noise_std
    q[Q["FT_KEY"]:Q["FT_KEY"] + 2] = _key_pair(ft.noise_stream.key)
    na = obs.n_axes
    q[Q["OBS_KD"]] = obs.discrete_gain
    q[Q["OBS_BIAS"]:Q["OBS_BIAS"] + na], q[Q["OBS_NOISE"]:Q["OBS_NOISE"] + na] = obs.bias, obs.noise_std
    q[Q["OBS_KEY"]:Q["OBS_KEY"] + 2] = _key_pair(obs.noise_stream.key)
    v = obs.vehicle
    J, c = np.asarray(v.inertia, dtype=float), np.asarray(v.com_offset, dtype=float)
    veh = ([v.mass, *v.inertia_entries, *c, v.gravity] if na == 6 else [v.mass, J[1, 1], c[0], c[2], v.gravity])
    q[Q["OBS_VEH"]:Q["OBS_VEH"] + len(veh)] = veh
    # The plant.
    cls = PlanarPlant if sc.model == "planar" else SpatialPlant
    q[Q["PLANT"]:Q["PLANT"] + kern.n_p] = kern.params(sc.contact, dt, cls.geometry_wheels(sc.geometry),
                                                      cls.env_vector(sc.vehicle, sc.surface, dt))
    return _Instance(sc, q, initial_state(sc), table, n_steps, every, sc.controller, rate_hz)


def _tables(instances: list[_Instance], kern: _LoopKernel, Qs: np.ndarray) -> np.ndarray:
    """Return the uncertainty series of a batch in one buffer (times then row-major values per table)."""
    parts, off = [np.zeros(1)], 1
    for b, inst in enumerate(instances):
        if inst.reference is not None:
            Qs[b, kern.Q["REF_TAB"]], Qs[b, kern.Q["REF_LEN"]] = off, len(inst.reference)
            parts.append(inst.reference.ravel())
            off += inst.reference.size
        t = inst.table
        if t["kind"] == 0:
            continue
        values = np.asarray(t["values"], dtype=float)
        times = np.asarray(t["times"], dtype=float) if t["kind"] != 2 else np.zeros(len(values))
        Qs[b, kern.Q["U_TAB"]], Qs[b, kern.Q["U_LEN"]] = off, len(values)
        parts += [times, values.ravel()]
        off += len(times) + values.size
    return np.concatenate(parts)


class CompiledLoop:
    """A batch of scenarios on the compiled closed loop (one library kind).

    Parameters
    ----------
    scenarios : sequence of Scenario
        Same model kind, number of wheels and friction directions (:func:`kernel_key`) and time
        step; everything else per instance.
    duration : float, optional
        Simulated time, s; default each scenario's (they must agree).
    threads : int, optional
        Threads the batch is split over; default min(2, CPUs available).
    replays : sequence of Replay or None, optional
        Per scenario: drive it by a logged reference from a given state (None: its own).
    """

    def __init__(self, scenarios, duration: float | None = None, threads: int | None = None, replays=None):
        self.scenarios = list(scenarios)
        if not self.scenarios:
            raise ValueError("scenarios: need at least one")
        keys = {kernel_key(sc) for sc in self.scenarios}
        if len(keys) > 1:
            raise ValueError(f"scenarios: one library kind per batch (model, wheels, friction directions), got "
                             f"{sorted(keys)}; simulate_batch groups them")
        dts = {sc.dt for sc in self.scenarios}
        if len(dts) > 1:
            raise ValueError(f"scenarios: one time step per batch, got {sorted(dts)}")
        durations = {sc.duration for sc in self.scenarios} if duration is None else {float(duration)}
        if len(durations) > 1:
            raise ValueError(f"scenarios: one duration per batch (pass duration=), got {sorted(durations)}")
        self.duration = durations.pop()
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration: must be finite and > 0, got {self.duration!r}")
        self.threads = min(2, len(os.sched_getaffinity(0))) if threads is None else int(threads)
        if self.threads < 1:
            raise ValueError(f"threads: must be >= 1, got {threads!r}")
        self.kernel = _kernel(self.scenarios[0])
        self.instances = [_instance(sc, self.kernel, self.duration) for sc in self.scenarios]
        if replays is not None:
            replays = list(replays)
            if len(replays) != len(self.instances):
                raise ValueError(f"replays: {len(replays)} for {len(self.instances)} scenarios")
            for inst, rep in zip(self.instances, replays):
                if rep is not None:
                    rep.apply(inst, self.kernel)
        self.stats = np.zeros(8, np.int64)

    def run(self, progress: bool = False, chunk_steps: int = 1000, results: bool = True) -> list[SimulationResult]:
        """Simulate every instance; one result (log and summary) per scenario, in order.

        Parameters
        ----------
        progress : bool
            A progress bar over the batch's plant steps.
        chunk_steps : int
            Plant steps per C call (the progress bar's and Ctrl-C's granularity).
        results : bool
            Make each instance's log and summary (False: the arrays only, an empty list).

        Afterwards, per instance: ``arrays_`` (log row name -> (B, ticks) array at the
        controller rate; rows after an instance's failure are zero, see ``steps_``),
        ``steps_`` (B,) the plant steps each took, ``failed_`` (B,) bool, ``final_states_``
        (B, n_x).
        """
        kern, inst = self.kernel, self.instances
        B = len(inst)
        Qs = np.stack([i.q for i in inst])
        tables = _tables(inst, kern, Qs)
        X0 = np.ascontiguousarray(np.stack([i.x0 for i in inst]))
        states = np.zeros(B * kern.state_bytes, np.uint8)
        code = np.zeros(1, np.int64)
        bad = kern.lib.cl_init(B, Qs.ctypes.data, kern.n_q, X0.ctypes.data, states.ctypes.data, code.ctypes.data)
        if bad:
            raise ValueError(f"{inst[bad - 1].scenario.name}: controller parameters: "
                             f"{kern.lib.cl_error_string(int(code[0])).decode()}")
        n_steps = inst[0].n_steps
        every = max(i.every for i in inst)
        n_ticks = max(-(-n_steps // i.every) for i in inst)
        rec = np.zeros((B, n_ticks, kern.n_rec))
        bar = None
        if progress:
            from ..progress import progress_bar

            bar = progress_bar(total=B * n_steps, desc=f"closed loop x{B}", unit="step", unit_scale=True,
                               leave=False, min_interval=10.0)
        t0 = time.perf_counter()
        avx2 = kern.isa("auto") == "avx2"
        k = 0
        while k < n_steps:
            k_end = min(n_steps, k + max(every, int(chunk_steps)))
            kern.lib.cl_run(B, k_end, Qs.ctypes.data, kern.n_q, tables.ctypes.data, states.ctypes.data,
                            rec.ctypes.data, n_ticks, self.threads, self.stats.ctypes.data, int(avx2))
            if bar is not None:
                bar.update(B * (k_end - k))
            k = k_end
        wall = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        status, X = np.zeros((B, 3), np.int64), np.zeros((B, kern.n_x))
        W, mem, maxima = np.zeros((B, kern.n_dof)), np.zeros((B, kern.n_mem)), np.zeros((B, 3))
        kern.lib.cl_read(B, states.ctypes.data, status.ctypes.data, X.ctypes.data, W.ctypes.data,
                         mem.ctypes.data, maxima.ctypes.data)
        self.final_states_ = X
        self.failed_ = status[:, 1] != 0
        self.steps_ = np.where(self.failed_, status[:, 1], n_steps)
        names = _record_columns(self.scenarios[0].geometry.n_wheels)
        self.arrays_ = {name: rec[:, :, col] for name, col in names.items()}
        if not results:
            return []
        return [self._result(b, rec[b], status[b], X[b], W[b], Qs[b], mem[b], maxima[b], wall / B)
                for b in range(B)]

    def _result(self, b, rec, status, x, w, q, mem, maxima, wall) -> SimulationResult:
        inst = self.instances[b]
        sc = inst.scenario
        failed, code = int(status[1]), int(status[2])
        last = failed - 1 if failed else inst.n_steps - 1
        error = None
        if failed:
            error = self._error(code, last, x, w, q, mem, sc.dt)
        n_rows = last // inst.every + 1
        names = log_rows(sc.geometry.n_wheels)
        columns = _record_columns(sc.geometry.n_wheels)
        rows = {name: rec[:n_rows, columns[name]] for name in names}
        rows["contact_mask"] = rows["contact_mask"].astype(np.int64)
        return make_result(rows, sc, inst.controller, inst.rate_hz, plant="compiled", duration=self.duration,
                           steps=last + 1, wall_seconds=wall, residual_max=float(maxima[0]),
                           penetration_max=float(maxima[1]), error=error, error_t=float(last * sc.dt),
                           error_step=int(last), backend="compiled", controller_fault_ticks=int(maxima[2]))

    def _error(self, code: int, k: int, x, w, q, mem, dt: float) -> str:
        kern = self.kernel
        if code == 4:
            return f"step {k} (t = {k * dt:.6g} s): the state became non-finite: {x!r}"
        if code == 5:
            return f"step {k} (t = {k * dt:.6g} s): the generated controller's step failed"
        if code == 3:
            return str(kern.failure(3, None, x, w, k, dt))
        par = q[kern.Q["PLANT"]:kern.Q["PLANT"] + kern.n_p]
        return str(kern.diagnose(x, w, par, mem, k, dt))


def _record_columns(n: int) -> dict[str, int]:
    """Log row name -> column of the C loop's record (:func:`_record`)."""
    R, _ = _offsets(_record(n))
    cols = {"t": R["T"]}
    for i, c in enumerate("wxyz"):
        cols[f"quat_{c}"] = R["QUAT"] + i
    for i, c in enumerate("xyz"):
        cols.update({f"pos_{c}": R["POS"] + i, f"vel_{c}": R["VEL"] + i, f"omega_{c}": R["OMEGA"] + i,
                     f"ref_{c}": R["REF"] + i, f"ref_v{c}": R["REF"] + 3 + i, f"ref_a{c}": R["REF"] + 6 + i})
        for block in ("CMD", "EST", "FT"):
            key = block.lower()
            cols[f"{key}_f_{c}"], cols[f"{key}_t_{c}"] = R[block] + i, R[block] + 3 + i
    for i in range(n):
        cols[f"fn_{i + 1}"], cols[f"true_fn_{i + 1}"] = R["FN"] + i, R["TRUEFN"] + i
        cols[f"true_gap_{i + 1}"] = R["GAP"] + i
    cols["ref_fz"], cols["contact_mask"] = R["FZ"], R["MASK"]
    return cols


def simulate_batch(scenarios, duration: float | None = None, threads: int | None = None,
                   progress: bool = False, batch_size: int = 256) -> list[SimulationResult]:
    """Simulate scenarios on the compiled closed loop, grouped by library kind and time step.

    Parameters
    ----------
    scenarios : sequence of Scenario
    duration : float, optional
        Simulated time for every scenario, s; default each scenario's own.
    threads : int, optional
        Threads per batch; default min(2, CPUs).
    progress : bool
        A progress bar per batch.
    batch_size : int
        Instances per C call (bounds the memory of the recorded logs).

    Returns
    -------
    list of SimulationResult
        In the order of ``scenarios``.
    """
    scenarios = list(scenarios)
    groups: dict[tuple, list[int]] = {}
    for i, sc in enumerate(scenarios):
        d = sc.duration if duration is None else float(duration)
        groups.setdefault((kernel_key(sc), sc.dt, d), []).append(i)
    results: dict[int, SimulationResult] = {}
    for (_, _, d), idx in groups.items():
        for start in range(0, len(idx), batch_size):
            part = idx[start:start + batch_size]
            loop = CompiledLoop([scenarios[i] for i in part], duration=d, threads=threads)
            for i, res in zip(part, loop.run(progress=progress)):
                results[i] = res
    return [results[i] for i in range(len(scenarios))]
