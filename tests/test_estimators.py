"""The estimator objects and their registry (core/estimators/registry.py): one choice of filter, engine and smoother,
made once; no filter, engine or smoother name compared anywhere else (issue 29)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.core.estimators import ekf_fast
from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators.ekf import Block4, FilterConfig, Tuning
from cdpr_cli.core.estimators.registry import FILTERS, EkfCompiled, EkfNumpy, UkfNumpy, choose, filter_kind
from cdpr_cli.core.mechanics.formulations import Penalty, Projection, UdwadiaKalaba, UdwadiaKalabaPhohomsiri

PACKAGE = Path(__file__).resolve().parents[1] / "cdpr_cli"
TUNING = Tuning(q=Block4(1e-10, 1e-5, 1e-10, 1e-5), r=1e-8, p0=Block4(1e-6, 1e-6, 1e-6, 1e-6))


def _cfg(form) -> FilterConfig:  # noqa: ANN001
    return FilterConfig(formulation=form, tuning=TUNING, sensors=(0, 1, 2))


def test_every_filter_is_an_algorithm_on_a_formulation_that_declares_its_parameters():
    assert set(FILTERS) == {"ekf-p", "ekf-uk", "ekf-ukp", "ukf-p", "ukf-uk", "ukf-ukp"}
    for kind in FILTERS.values():
        assert kind.algorithm in estimators.ALGORITHMS
        assert kind.label.lower() == kind.name
        form = kind.formulation()
        assert form.parameters and all(hasattr(form, p) for p in form.parameters)
        assert set(form.stabilisation) <= set(form.parameters)
    assert Penalty.parameters == ("alpha", "xi", "omega") and UdwadiaKalaba.parameters == ("chi", "phi")
    assert UdwadiaKalabaPhohomsiri.parameters == UdwadiaKalaba.parameters


def test_kernel_coefficients_are_the_formulations_own():
    assert Penalty(alpha=2e6, xi=0.5, omega=20.0).coefficients() == (20.0, 400.0, 2e6)
    assert UdwadiaKalabaPhohomsiri(chi=300.0, phi=400.0).coefficients() == (600.0, 160000.0, 0.0)
    assert [f.kernel for f in (Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri, Projection)] == [0, 1, 2, None]
    assert not ekf_fast.supports(_cfg(Projection()))


def test_choose_makes_the_choice_once():
    uk = filter_kind("ekf-uk")
    assert type(choose(uk, "numpy", _cfg(UdwadiaKalaba()))) is EkfNumpy
    assert type(choose(uk, "compiled", _cfg(UdwadiaKalaba()))) is EkfCompiled
    assert type(choose(filter_kind("ukf-uk"), "auto", _cfg(UdwadiaKalaba()))) is UkfNumpy
    with pytest.raises(ValueError, match="ukf-p has no compiled engine"):
        choose(filter_kind("ukf-p"), "compiled", _cfg(Penalty()))
    with pytest.raises(ValueError, match="unknown engine 'gpu'"):
        choose(uk, "gpu", _cfg(UdwadiaKalaba()))
    with pytest.raises(ValueError, match="unknown filter 'ekf-x'"):
        filter_kind("ekf-x")
    assert estimators.smoothed("rts") and not estimators.smoothed("none")


@pytest.mark.parametrize("built", [True, False])
def test_auto_runs_numpy_on_a_short_log_until_the_kernels_are_built(monkeypatch, built):
    """A first run on a new machine does not wait a minute for a build that the numpy filter beats; a log long
    enough to repay the build takes the compiled filter whether built or not (and says so, build_note)."""
    monkeypatch.setattr(ekf_fast, "compiled_for", lambda smoother: built)
    p = filter_kind("ekf-p")
    short = estimators.BUILD_BREAK_EVEN_STEPS // 2
    assert type(choose(p, "auto", _cfg(Penalty()), steps=short)) is (EkfCompiled if built else EkfNumpy)
    assert type(choose(p, "auto", _cfg(Penalty()), steps=short, smoothed=True)) is EkfCompiled  # two passes
    assert type(choose(p, "auto", _cfg(Penalty()), steps=10 * short)) is EkfCompiled
    assert type(choose(p, "numpy", _cfg(Penalty()), steps=10 * short)) is EkfNumpy


def test_a_build_is_said_once_in_one_line(monkeypatch):
    from cdpr_cli.jobs import estimate as est

    notes = []

    class Notes:
        def start(self, total, label):  # noqa: ANN001
            pass

        def advance(self, k):  # noqa: ANN001
            pass

        def note(self, text):  # noqa: ANN001
            notes.append(text)

    line = str(PACKAGE.parent / "sample_logs" / "line_encoder.mcap")
    cfg = est.EstimateConfig(log=line, sensors=(1, 2, 3), engine="numpy")
    est.run(cfg, Notes())
    assert notes == []  # numpy builds nothing
    monkeypatch.setattr(EkfCompiled, "needs_build", lambda self, smoothed: True)
    prep = est.prepare(est.EstimateConfig(log=line, sensors=(1, 2, 3), engine="compiled"))
    est.build_note(prep, Notes())
    assert len(notes) == 1 and "building the compiled filter" in notes[0] and "\n" not in notes[0]


def test_compiled_for_reads_numbas_index(monkeypatch):
    """The build check answers from numba's own cache index: False for a kernel with no build on disk."""
    K = ekf_fast.kernels()
    monkeypatch.setattr(K.run_chunk._cache._cache_file, "_load_index", lambda: {})
    assert ekf_fast.compiled_for(False) is False


_COMPARED = re.compile(
    r"""(==|!=|\bin\b|\bis\b)\s*\(?\s*["'](ekf-p|ekf-uk|ekf-ukp|ukf-p|ukf-uk|ukf-ukp|rts|compiled|numpy)["']"""
    r"""|["'](ekf-p|ekf-uk|ekf-ukp|ukf-p|ukf-uk|ukf-ukp|rts|compiled|numpy)["']\s*(==|!=)"""
    r"""|\bis\s+ekf_fast\.run_filter_fast""")


def test_no_filter_engine_or_smoother_name_is_compared_outside_the_registry():
    hits = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "registry.py":
            continue
        for no, text in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if _COMPARED.search(text.split("#", 1)[0]):
                hits.append(f"{path.relative_to(PACKAGE)}:{no}: {text.strip()}")
    assert not hits, "\n".join(hits)


def test_the_regex_catches_what_it_is_for():
    for bad in ('if cfg.smoother == "rts":', "x = 'ekf-p' != name", 'if prep.filt is ekf_fast.run_filter_fast:',
                'if engine in ("compiled", "auto"):'):
        assert _COMPARED.search(bad), bad
    assert not _COMPARED.search('filter: str = "ekf-p"')


def test_numpy_and_compiled_estimators_agree(paper_robot):
    """The same FilterInputs through both engines' objects: the numbers to 1e-8 (the kernels' promise)."""
    from conftest import random_consistent_state

    from cdpr_cli.core.estimators.ekf import initial_state
    from cdpr_cli.core.estimators.registry import FilterInputs

    rng = np.random.default_rng(7)
    q, _ = random_consistent_state(paper_robot, rng)
    N = 200
    t = np.arange(N) * 1e-3
    theta = np.tile(q[3:], (N, 1)) + 1e-4 * rng.normal(size=(N, paper_robot.n))
    effort = np.full((N, paper_robot.n), -0.3)
    x0 = initial_state(paper_robot, q[:3], theta[0], (0, 1, 2))
    inp = FilterInputs(paper_robot, t, theta, effort, "torque", x0, _cfg(UdwadiaKalaba()))
    a, b = EkfNumpy().run(inp, record_cov=True), EkfCompiled().run(inp, record_cov=True)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-8, atol=1e-9)  # the kernels' |Δx| ≤ 1e-8 (bench_ekf)
    (xa, sa), (xb, sb) = EkfNumpy().smooth(inp, a), EkfCompiled().smooth(inp, b)
    np.testing.assert_allclose(xb, xa, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(sb, sa, rtol=1e-6, atol=1e-15)
    parts = list(EkfNumpy().parts(inp, 64))
    assert [s for s, _ in parts] == [0, 64, 128, 192]
    np.testing.assert_array_equal(np.vstack([p.x for _, p in parts]), a.x)


def test_many_runs_build_the_kernels_once_up_front(monkeypatch):
    """A batch, a sweep or a fit of short logs would each run on numpy while the kernels are unbuilt; together they
    repay the build, which then runs once, said in one line, before the workers start."""
    from cdpr_cli.jobs.estimate import EstimateConfig, build_kernels_once

    built, notes = [], []
    monkeypatch.setattr(ekf_fast, "compiled_for", lambda smoother: False)
    monkeypatch.setattr(ekf_fast, "build", lambda smoother: built.append(smoother))
    two = [EstimateConfig(log="a.mcap"), EstimateConfig(log="b.mcap", smoother="rts")]
    build_kernels_once(two, notes.append)
    assert built == [True] and len(notes) == 1 and "building the compiled filter" in notes[0]
    for cfgs in ([two[0]],  # one run decides for itself (choose)
                 [EstimateConfig(log="a.mcap", engine="numpy")] * 2,
                 [EstimateConfig(log="a.mcap", filter="ukf-uk")] * 2):  # no compiled UKF
        build_kernels_once(cfgs, notes.append)
    assert built == [True] and len(notes) == 1
    monkeypatch.setattr(ekf_fast, "compiled_for", lambda smoother: True)
    build_kernels_once(two, notes.append)
    assert built == [True]
