"""Synthetic logs shared by the ingest tests, and the checks every writer applies before writing."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.errors import CdprError, InputError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.log import Log, Truth

# A value that must survive both formats: newlines, quotes, a colon, a fake comment and a fake header.
TRICKY_TOML = '[robot]\nname = "paper: v2"\n# t,theta_1,current_1\n\n[[cable]]\nexit_point = [0.5, -0.5, 2.0]\n'
T0_NS = 1_700_000_000_123_456_789


def make_log(n: int = 4, N: int = 40, *, effort_kind: str = "current", truth: bool = False, seed: int = 0,
             t0_ns: int = T0_NS, nan: bool = True, metadata: dict[str, str] | None = None) -> Log:
    """A log with times on a 1 ns grid (exactly representable by MCAP), NaNs in theta, -0.0, extremes."""
    rng = np.random.default_rng(seed)
    offsets = np.cumsum(rng.integers(1, 3_000_000, N))
    offsets -= offsets[0]
    t = offsets / 1e9
    theta = rng.normal(0, 3, (N, n))
    effort = rng.normal(0, 2, (N, n))
    if N > 2:
        effort[1, 0] = -0.0
        effort[2, -1] = 5e-324  # the smallest subnormal
        theta[2, 0] = 1.7976931348623157e308
    if nan and N > 1:
        theta[rng.random((N, n)) < 0.1] = np.nan
        theta[1, n - 1] = np.nan
    tr = None
    if truth:
        tr = Truth(p=rng.normal(size=(N, 3)), v=rng.normal(size=(N, 3)), theta=rng.normal(size=(N, n)),
                   omega=rng.normal(size=(N, n)), tension=rng.uniform(0, 80, (N, n)))
    meta = {"robot_toml": TRICKY_TOML, "seed": str(seed), "note": "café ∑ \"quoted\"\ttab", "empty": ""}
    return Log(t=t, theta=theta, effort=effort, effort_kind=effort_kind, t0_ns=t0_ns, truth=tr,
               motor_names=tuple(f"winch-{i} {chr(65 + i)}" for i in range(n)), robot_name="paper rig #2",
               metadata=meta if metadata is None else metadata)


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def assert_same_log(a: Log, b: Log) -> None:
    """Bit-for-bit equality of every array (NaN positions, -0.0) and of all header fields."""
    for key in ("t", "theta", "effort"):
        x, y = getattr(a, key), getattr(b, key)
        assert x.shape == y.shape, key
        assert np.array_equal(_bits(x), _bits(y)), key
    assert (a.truth is None) == (b.truth is None)
    if a.truth is not None:
        for key in ("p", "v", "theta", "omega", "tension"):
            assert np.array_equal(_bits(getattr(a.truth, key)), _bits(getattr(b.truth, key))), key
    assert (a.effort_kind, a.t0_ns, a.motor_names, a.robot_name) == \
        (b.effort_kind, b.t0_ns, b.motor_names, b.robot_name)
    assert a.metadata == b.metadata


def assert_error(exc: CdprError, path: Path, *where: str) -> None:
    """The one-line message names the file and each expected location fragment."""
    msg = str(exc)
    assert "\n" not in msg
    assert path.name in msg, msg
    for frag in where:
        assert re.search(frag, msg), f"{frag!r} not in {msg!r}"


@pytest.mark.parametrize("ext", ["mcap", "csv"])
@pytest.mark.parametrize("change, where", [
    (lambda d: d.update(t=np.zeros(0), theta=np.zeros((0, 4)), effort=np.zeros((0, 4))), "no samples"),
    (lambda d: d["effort"].__setitem__((3, 2), np.inf), r"current\[3\] = inf at sample 4"),
    (lambda d: d["effort"].__setitem__((0, 0), np.nan), r"current\[1\] = nan at sample 1"),
    (lambda d: d["theta"].__setitem__((5, 1), -np.inf), r"theta\[2\] = -inf at sample 6"),
    (lambda d: d["t"].__setitem__(7, np.nan), "t = nan at sample 8"),
    (lambda d: d.update(metadata={"robot_name": "x"}), "reserved"),
    (lambda d: d.update(metadata={"bad key": "x"}), "not valid"),
    (lambda d: d.update(metadata={"k": 3}), "not a string"),
    (lambda d: d.update(motor_names=("a", "a", "b", "c")), "duplicate motor names"),
])
def test_writers_refuse_unrepresentable_logs(tmp_path, ext, change, where):
    base = make_log(nan=False)
    fields = {"t": base.t.copy(), "theta": base.theta.copy(), "effort": base.effort.copy(),
              "metadata": dict(base.metadata), "motor_names": base.motor_names}
    change(fields)
    log = Log(effort_kind="current", t0_ns=T0_NS, **fields)
    out = tmp_path / f"out.{ext}"
    out.write_bytes(b"old content")
    with pytest.raises(InputError) as info:
        write_log(log, out)
    assert_error(info.value, out, where)
    assert out.read_bytes() == b"old content"  # nothing written, nothing replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]


@pytest.mark.parametrize("ext", ["mcap", "csv"])
def test_writers_refuse_truth_of_the_wrong_shape(tmp_path, ext):
    log = make_log(n=3, N=10, truth=True)
    bad = Truth(p=log.truth.p, v=log.truth.v, theta=log.truth.theta[:, :2], omega=log.truth.omega,
                tension=log.truth.tension)
    out = tmp_path / f"x.{ext}"
    with pytest.raises(InputError) as info:
        write_log(Log(t=log.t, theta=log.theta, effort=log.effort, truth=bad), out)
    assert_error(info.value, out, r"truth\.theta has shape \(10, 2\), expected \(10, 3\)")
    assert not out.exists()


@pytest.mark.parametrize("ext", ["mcap", "csv"])
def test_one_sample_and_one_motor(tmp_path, ext):
    log = make_log(n=1, N=1, truth=True, metadata={})
    write_log(log, tmp_path / f"x.{ext}")
    assert_same_log(read_log(tmp_path / f"x.{ext}"), log)
