"""The filter's output as parts in order, ahead of their consumer: the compiled loop streamed or the numpy
reference cut up (:func:`parts`), with the RTS backward pass spilled to disk (:func:`smoothed_parts`), in a
background thread (:func:`ahead`)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cdpr_cli.core.estimators.ekf import EstimateResult, SampleTimeVelocity
from cdpr_cli.jobs.prepare import FilterErrors, Prepared
from cdpr_cli.progress import Progress


class _Stopped(Exception):
    """The consumer of a streamed run went away (an error, Ctrl-C): the numpy filter stops at its next report."""


class Stop(threading.Event):
    """Set when the consumer of a streamed run went away; ``interrupted`` when by Ctrl-C or SIGTERM (then nobody
    waits for the filter thread: the process, or a batch's worker, exits once its outputs are removed)."""

    interrupted = False


def _stopper(stop: threading.Event | None):  # noqa: ANN202 - a progress callback
    def check(k: int) -> None:
        if stop is not None and stop.is_set():
            raise _Stopped

    return check


def parts(prep: Prepared, chunk: int, stop: threading.Event | None = None) -> Iterator[tuple[int, EstimateResult]]:
    """The filter's output in order, ``chunk`` samples at a time (the compiled loop streams; the numpy
    reference runs whole and is cut up, and stops within 1/200 of the log once ``stop`` is set)."""
    with FilterErrors(prep):
        yield from prep.estimator.parts(prep.inputs(), chunk, _stopper(stop), record_cov=prep.record_cov)


def _diagonal(ns: int) -> np.ndarray:
    """Positions of the diagonal in a packed upper triangle (ekf.pack_upper) of an ns × ns matrix."""
    return np.cumsum(np.r_[0, np.arange(ns, 1, -1)])


def with_consider(sigma: np.ndarray, cov_consider: np.ndarray | None) -> np.ndarray:
    """A smoothed σ with the stated geometry uncertainty's part added (cdpr_cli.core.estimators.consider): the filtered
    D Σ_g Dᵀ of the same sample, since the smoother's gain uses P alone and cannot remove a geometry error."""
    if cov_consider is None:
        return sigma
    return np.sqrt(sigma**2 + np.maximum(cov_consider[:, _diagonal(sigma.shape[1])], 0.0))


def smoothed_parts(prep: Prepared, chunk: int, where: Path, progress: Progress,
                    stop: threading.Event | None = None) -> Iterator[tuple[int, EstimateResult]]:
    """The filter's parts with their RTS-smoothed state and σ, in order, for a log of any length.

    The forward pass spills each part's posteriors (x, packed P, tension and its σ, NIS, counts, timings: ~1 kB a
    sample) to an unlinked temporary file next to the output; the backward pass reads them back a
    part at a time in reverse and spills the smoothed x, σ and the velocities' lag-one cross-covariances to a
    second one; the parts are then read forward and yielded, their smoothed velocities taken to the samples'
    times (:class:`~cdpr_cli.core.estimators.ekf.SampleTimeVelocity`, the row before each part carried).
    Memory: one part of matrices at a time; both files vanish when closed, on success or failure alike (they have
    no name on disk).
    """
    import tempfile

    n, ns = prep.robot.n, prep.fcfg.tuning.state_size(prep.robot.s, prep.robot.n)
    nc = ns * (ns + 1) // 2
    ncc = nc if prep.record_cov and prep.model_robot.consider_sigma() is not None else 0  # packed D Σ_g Dᵀ
    width = ns + nc + 2 * n + 5 + ncc
    meta: dict = {}
    bounds: list[tuple[int, int]] = []
    with tempfile.TemporaryFile(dir=where, prefix=".cdpr-spill-") as fwd, \
            tempfile.TemporaryFile(dir=where, prefix=".cdpr-smooth-") as bwd:
        for start, part in ahead(parts(prep, chunk, stop), stop=stop):
            m = part.t.shape[0]
            rec = np.empty((m, width))
            rec[:, :ns], rec[:, ns:ns + nc], rec[:, ns + nc:ns + nc + n] = part.x, part.cov, part.tension
            rec[:, ns + nc + n + ncc:ns + nc + 2 * n + ncc] = part.tension_sigma
            rec[:, -5], rec[:, -4], rec[:, -3], rec[:, -2] = part.nis, part.n_obs, part.predict_s, part.correct_s
            rec[:, -1] = part.gaps
            if ncc:
                rec[:, ns + nc + n:ns + nc + n + ncc] = part.cov_consider
            fwd.write(rec.tobytes())
            bounds.append((start, start + m))
            meta = part.meta
            progress.advance(m)
        sm = prep.estimator.smoother(prep.inputs())

        def read(f, a: int, b: int, w: int) -> np.ndarray:  # noqa: ANN001
            f.seek(a * w * 8)
            return np.frombuffer(f.read((b - a) * w * 8), dtype=np.float64).reshape(b - a, w)

        s = prep.robot.s
        ws = 2 * ns + s  # smoothed x, σ and the velocities' lag-one cross-covariances
        bwd.truncate(bounds[-1][1] * ws * 8 if bounds else 0)
        for a, b in reversed(bounds):
            rec = read(fwd, a, b, width)
            bwd.seek(a * ws * 8)
            bwd.write(np.hstack(sm.block(a, b, rec[:, :ns], rec[:, ns:ns + nc])).tobytes())
            progress.advance(b - a)
        t = prep.log.t
        at = SampleTimeVelocity(t, sm.steps, s)  # carries each part's last row to the next
        for a, b in bounds:
            rec, smo = read(fwd, a, b, width), read(bwd, a, b, ws)
            x = rec[:, :ns]
            cov = rec[:, ns:ns + nc]
            cc = rec[:, ns + nc + n:ns + nc + n + ncc] if ncc else None
            xs, ss = at.part(a, smo[:, :ns], smo[:, ns:2 * ns], smo[:, 2 * ns:])
            var = cov[:, _diagonal(ns)] + (0.0 if cc is None else cc[:, _diagonal(ns)])
            yield a, EstimateResult(t=t[a:b], x=x, sigma=np.sqrt(np.maximum(var, 0.0)), cov_consider=cc,
                                    tension=rec[:, ns + nc:ns + nc + n],
                                    tension_sigma=rec[:, ns + nc + n + ncc:ns + nc + 2 * n + ncc], nis=rec[:, -5],
                                    n_obs=rec[:, -4].astype(int),
                                    predict_s=rec[:, -3], correct_s=rec[:, -2], gaps=rec[:, -1].astype(bool), n=n,
                                    meta=meta, cov=cov, x_smooth=xs, sigma_smooth=with_consider(ss, cc))


_END = object()
_JOIN_GRACE = 0.25  # s: the longest a stopped stream waits for its producer thread
# parts the filter may finish ahead of the consumer: one keeps the hour's peak RSS inside its 1.5 GB goal; a second
# shortens the filter's waits a little for more memory than that goal has to spare (benchmarks/bench_stream.py,
# benchmarks/RESULTS.md)
AHEAD = 1


def ahead(items: Iterator, depth: int = AHEAD, stop: threading.Event | None = None) -> Iterator:
    """``items`` produced in a background thread, up to ``depth`` ahead of the consumer; an exception
    in the producer is raised in the consumer, and a consumer that stops early stops the producer
    (sets ``stop``, which the producer may watch inside a long item)."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = stop if stop is not None else threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((True, item)):
                    return
            put((True, _END))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, raised there
            put((False, exc))

    worker = threading.Thread(target=produce, name="cdpr-filter", daemon=True)
    worker.start()
    interrupted = False
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is _END:
                return
            yield item
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        stop.set()
        # A consumer that stopped (an error) waits for the producer only briefly: the numpy loop stops at
        # its next report, but a compiled part runs to its end (seconds on a long log) and then finds
        # ``stop`` set. Left alone, the daemon thread ends there. Ctrl-C/SIGTERM does not wait at all: the
        # process exits (or a batch's worker does) once its outputs are removed.
        if not (interrupted or getattr(stop, "interrupted", False)):
            worker.join(_JOIN_GRACE)
