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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    width = max(len(r.name) for r in results) if results else 0
    for r in results:
        ratio = f"{r.ratio:,.0f}x peer" if r.ratio is not None else ""
        print(f"{r.name:<{width}}  {r.value:12.4g} {r.unit:<10} {ratio:>14}  target {r.target or '-'}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
