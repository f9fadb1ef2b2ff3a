"""A first run on a new machine: building the compiled kernels against the numpy filter, side by side in one run.

    PYTHONPATH=. python benchmarks/bench_first_run.py [--samples 1000] [--json PATH]

Measures, each in a fresh process with an empty numba cache of its own (the checkout's cache is untouched):

* the build of the filter's kernels (``constrain_state`` and ``run_chunk``: a compiled run of a few samples) and
  of the smoother's (``smooth_chunk`` besides), wall seconds;
* the numpy EKF's time per step (forward pass; EKF-P and EKF-UK, sensors tuning, the line log's first
  ``--samples`` samples, best of 3) and the numpy smoother's;
* the README's first command (``cdpr estimate sample_logs/line_encoder.mcap --sensors 1,2,3``) as it runs now
  (``--engine auto``: numpy while the kernels are unbuilt) and with ``--engine compiled``, wall seconds.

The break-even log length build / numpy step is what :data:`cdpr_cli.core.estimators.registry.BUILD_BREAK_EVEN_STEPS`
stands for: below it the numpy filter finishes before the build would.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import best_of, publish  # noqa: E402

from cdpr_cli.core.estimators.registry import BUILD_BREAK_EVEN_STEPS, EkfNumpy  # noqa: E402
from cdpr_cli.jobs.estimate import EstimateConfig  # noqa: E402
from cdpr_cli.jobs.prepare import prepare  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_logs" / "line_encoder.mcap"
_BUILD = ("from cdpr_cli.jobs.estimate import EstimateConfig; from cdpr_cli.jobs.prepare import prepare; "
          "from cdpr_cli.core.estimators.registry import EkfCompiled; from dataclasses import replace; import sys; "
          "p = prepare(EstimateConfig(log=sys.argv[1], sensors=(1, 2, 3), engine='numpy')); i = p.inputs(); "
          "i = replace(i, t=i.t[:20], theta=i.theta[:20], effort=i.effort[:20]); r = EkfCompiled().run(i, "
          "record_cov=True); sys.argv[2] == 'rts' and EkfCompiled().smooth(i, r)")


def _fresh(cmd: list[str]) -> float:
    """Wall seconds of ``cmd`` in a process with an empty numba cache of its own."""
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
        t0 = time.perf_counter()
        subprocess.run([c.replace("{out}", str(Path(out) / "o")) for c in cmd], check=True, env=env, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def _said(res: dict, key: str, value: float) -> None:
    res[key] = value
    print(f"{key}: {value:.4g}", file=sys.stderr, flush=True)  # a long run's figures as they come


def run(samples: int) -> dict:
    py = sys.executable
    res: dict = {"samples": samples, "break_even_steps_in_code": BUILD_BREAK_EVEN_STEPS}
    first = [py, "-m", "cdpr_cli", "estimate", str(LOG), "--sensors", "1,2,3", "-q", "-o", "{out}"]
    _said(res, "first_command_auto_s", _fresh(first))
    _said(res, "build_filter_s", _fresh([py, "-c", _BUILD, str(LOG), "none"]))
    for name in ("ekf-p", "ekf-uk"):
        prep = prepare(EstimateConfig(log=str(LOG), filter=name, sensors=(1, 2, 3), engine="numpy"))
        inp = prep.inputs()
        inp = replace(inp, t=inp.t[:samples], theta=inp.theta[:samples], effort=inp.effort[:samples])
        est = EkfNumpy()
        t_f, r = best_of(lambda inp=inp, est=est: est.run(inp, record_cov=True), 3)
        t_s, _ = best_of(lambda inp=inp, est=est, r=r: est.smooth(inp, r), 3)
        _said(res, f"numpy_{name}_step_us", 1e6 * t_f / (samples - 1))
        _said(res, f"numpy_{name}_smooth_step_us", 1e6 * t_s / (samples - 1))
    step = max(res["numpy_ekf-p_step_us"], res["numpy_ekf-uk_step_us"]) * 1e-6
    res["break_even_steps"] = res["build_filter_s"] / step
    _said(res, "first_command_compiled_s", _fresh([*first, "--engine", "compiled"]))
    _said(res, "build_filter_and_smoother_s", _fresh([py, "-c", _BUILD, str(LOG), "rts"]))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    r = run(a.samples)
    text = "\n".join([
        f"build of the filter kernels: {r['build_filter_s']:.1f} s (with the smoother's: "
        f"{r['build_filter_and_smoother_s']:.1f} s)",
        f"numpy step: EKF-P {r['numpy_ekf-p_step_us']:.0f} µs, EKF-UK {r['numpy_ekf-uk_step_us']:.0f} µs "
        f"(smoother {r['numpy_ekf-p_smooth_step_us']:.0f} / {r['numpy_ekf-uk_smooth_step_us']:.0f} µs)",
        f"break-even: {r['break_even_steps']:.3g} steps (in the code: {r['break_even_steps_in_code']})",
        f"README's first command, fresh cache: auto {r['first_command_auto_s']:.1f} s, "
        f"--engine compiled {r['first_command_compiled_s']:.1f} s",
    ])
    publish(r, text, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
