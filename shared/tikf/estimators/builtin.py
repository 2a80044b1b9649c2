"""The built-in estimators written against :mod:`tikf.estimators`: ``tikf`` (the surgeon-side delay-aware filter,
``now`` and ``commanded``), ``paper`` (Algorithm 1, position only), ``zoh`` (the newest sample) and ``dr`` (the dead
reckoner, ``now`` and ``commanded``), each instrument's position, orientation and jaw where the model has their maps.

Each has both paths of the protocol: the per-tick methods, on the live estimator's compiled per-tick objects
(:mod:`tikf.filters`: :class:`~tikf.filters.SurgeonFilter`, :class:`~tikf.filters.PaperFilter`,
:class:`~tikf.filters.ZohFilter`, :class:`~tikf.filters.PoseEstimator`), and ``run_offline``, the compiled
whole-trial kernels the offline evaluation runs (:func:`tikf.filters.run_loop`, :func:`tikf.filters.run_pose`).
The two give the same estimates (``tests/unit/test_estimators.py``, 1e-9); the dead reckoner's per-tick path is
plain numpy.
"""

from __future__ import annotations

import numpy as np

from tikf.data.columns import column_slice
from tikf.estimators import OfflineRun, Sample, TrialInfo
from tikf.filters import (
    LIVE,
    Arrays,
    Arrivals,
    Baselines,
    Columns,
    LiveTick,
    PoseArrays,
    PoseEstimator,
    run_loop,
    run_pose,
)
from tikf.filters import pose_kernels as PK
from tikf.model import Model, output_column

MASTER, PSM = 0, 1
# the pose outputs of each estimate: (quaternion, its covariance or None), (jaw, its variance or None)
_POSE = {"now": ((PK.O_NOW_Q, PK.O_NOW_COV), (PK.O_JAW, PK.O_JAW_VAR)),
         "commanded": ((PK.O_CMD_Q, PK.O_CMD_COV), (PK.O_JAW_CMD, PK.O_JAW_CMD_VAR)),
         "zoh": ((PK.O_ZOH_Q, None), (PK.O_JAW_ZOH, None)), "dr": ((PK.O_DR_Q, None), (PK.O_JAW_DR, None))}


def as_model(model) -> Model:
    """A :class:`tikf.model.Model` (a position model alone becomes one instrument without maps)."""
    return model if hasattr(model, "instruments") else Model.from_position(model)


def _pose_fields(which: str, prefix: str, r: np.ndarray, rot: bool, jaw: bool, series: bool = False) -> dict:
    """The fields of estimate ``which``'s orientation and jaw in pose outputs ``r`` (OUT,) — or (N, OUT) with
    ``series`` —, named ``{prefix}quat``, ``{prefix}quat_cov``, ``{prefix}jaw``, ``{prefix}jaw_var``."""
    (q, qc), (j, jv) = _POSE[which]
    out = {}
    if rot:
        out[f"{prefix}quat"] = r[..., q:q + 4]
        if qc is not None:
            c = r[..., qc:qc + 9]
            out[f"{prefix}quat_cov"] = c.reshape(-1, 3, 3) if series else c.reshape(3, 3)
    if jaw:
        out[f"{prefix}jaw"] = r[..., j]
        if jv is not None:
            out[f"{prefix}jaw_var"] = r[..., jv]
    return out


class _Builtin:
    """What the built-ins share: the instruments' maps, one pose estimator (per-tick path) or the pose kernels' run
    (batch path, computed once per run for every built-in), the rows that arrived since the last tick."""

    name = ""
    pose_estimates: tuple[str, ...] = ()  # which pose outputs this estimator publishes ("now"/"commanded", …)

    # ------------------------------------------------------------------------------------ per tick
    def start(self, trial: TrialInfo, model) -> None:
        self.model = m = as_model(model)
        self.sides = trial.sides
        self.H = int(trial.history)
        self.maps = {s: (m.instruments[s].orientation is not None, m.instruments[s].jaw is not None)
                     for s in self.sides}
        self.arr = Arrivals(width=38)
        pa = _pose_arrays(m, self.sides, self.H)
        self.pose = None
        if self.pose_estimates and pa.any:
            self.pose = PoseEstimator(pa)
            self.pose.start(0, np.asarray(trial.initial_mtm, dtype=np.float64),
                            np.asarray(trial.initial_psm, dtype=np.float64))
        self._start_positions(trial)

    def _start_positions(self, trial: TrialInfo) -> None:
        raise NotImplementedError

    def on_command(self, seq: int, row) -> None:
        self.arr.add(MASTER, int(seq), row)

    def on_sample(self, sample: Sample) -> None:
        self.arr.add(PSM, int(sample.seq), sample.row, echo=int(sample.echo))

    def tick(self, k: int) -> dict:
        pos, r = self._tick_all(k)
        self.arr.clear()
        out = {}
        for i, side in enumerate(self.sides):
            d = pos[side]
            if r is not None:
                rot, jaw = self.maps[side]
                for which, prefix in zip(self.pose_estimates, ("", "commanded_"), strict=False):
                    d.update({f: np.array(v) for f, v in _pose_fields(which, prefix, r[i], rot, jaw).items()})
            out[side] = d
        return out

    def _tick_all(self, k: int) -> tuple[dict, np.ndarray | None]:
        """Tick k of the positions (per side its fields) and of the pose estimator (its outputs, or None)."""
        pos = self._tick_positions(k)
        return pos, self.pose.advance(k, self.arr) if self.pose is not None else None

    def _tick_positions(self, k: int) -> dict:
        raise NotImplementedError

    # ------------------------------------------------------------------------------------ the whole trial
    def run_offline(self, run: OfflineRun) -> dict:
        """Every tick's estimates at once, from the compiled whole-trial kernels."""
        m = as_model(run.model)
        po = _pose_run(run, m) if self.pose_estimates else None
        res = {}
        for i, side in enumerate(run.trial.sides):
            d = self._positions(run, m, side)
            if po is not None:
                rot, jaw = (m.instruments[side].orientation is not None, m.instruments[side].jaw is not None)
                for which, prefix in zip(self.pose_estimates, ("", "commanded_"), strict=False):
                    d.update(_pose_fields(which, prefix, po[:, i], rot, jaw, series=True))
            res[side] = d
        return res

    def _positions(self, run: OfflineRun, model: Model, side: str) -> dict:
        raise NotImplementedError


def _pose_arrays(model: Model, sides, H: int) -> PoseArrays:
    return PoseArrays([(model.instruments[s].mtm, model.instruments[s].psm, model.instruments[s].orientation,
                        model.instruments[s].jaw) for s in sides], history=H)


def _pose_run(run: OfflineRun, model: Model):
    """The pose kernels' outputs for this run (N × I × OUT), computed once for every built-in (``run.memo``); None
    when no instrument has a map."""
    if "pose" not in run.memo:
        pa = run.prepared.pose if run.prepared is not None else _pose_arrays(model, run.trial.sides, run.trial.history)
        run.memo["pose"] = run_pose(pa, run.kin_known(), run)["out"] if pa is not None and pa.any else None
    return run.memo["pose"]


def _instrument(run: OfflineRun, model: Model, side: str) -> tuple[Arrays, np.ndarray, np.ndarray]:
    """(arrays, raw master columns, the PSM positions known by echo) of one instrument for the kernels."""
    key = f"instrument:{side}"
    if key not in run.memo:
        pos = model.instruments[side].position
        ins = None
        if run.prepared is not None:
            ins = next((x for x in run.prepared.instruments if x.side == side), None)
        ar = ins.ar if ins is not None else Arrays.of(pos)
        raw = ins.raw if ins is not None else ar.raw(run.kin_known())
        sl = column_slice(output_column(pos))
        Z = np.ascontiguousarray(run.kin_known()[:, sl])
        run.memo[key] = (ar, raw, Z)
    return run.memo[key]


def _loop(run: OfflineRun, model: Model, side: str, which: str) -> dict:
    ar, raw, Z = _instrument(run, model, side)
    return run_loop(ar, raw, Z, run, history=int(run.trial.history), which=(which,),
                    rate_hz=run.trial.rate_hz)[which]


class _Filtered(_Builtin):
    """A built-in on one of the live position filters (:data:`tikf.filters.LIVE`)."""

    live = ""

    def _start_positions(self, trial: TrialInfo) -> None:
        mrow, prow = (np.asarray(r, dtype=np.float64) for r in (trial.initial_mtm, trial.initial_psm))
        self.filters = {}
        for side in self.sides:
            pos = self.model.instruments[side].position
            cols = Columns.of(pos)
            f = LIVE[self.live](pos, history=self.H, columns=cols)
            f.start(0, mrow[cols.in_cols], prow[cols.z_cols])
            self.filters[side] = f


class Tikf(_Filtered):
    """The surgeon-side delay-aware filter: ``now`` and ``commanded``, each with its calibrated variance, for the
    position, orientation and jaw (see the README's "The science")."""

    name = "tikf"
    live = "tikf"
    pose_estimates = ("now", "commanded")

    def _start_positions(self, trial: TrialInfo) -> None:
        """The filters, and with them every instrument's baselines and the pose estimator in one compiled call per
        tick (:class:`tikf.filters.LiveTick`), as the live estimator ticks them: the same numbers as the separate
        calls, bit for bit."""
        super()._start_positions(trial)
        mrow, prow = (np.asarray(r, dtype=np.float64) for r in (trial.initial_mtm, trial.initial_psm))
        pairs = []
        for side, f in self.filters.items():
            b = Baselines(self.model.instruments[side].position, history=self.H, columns=f.cols)
            b.start(0, mrow[f.cols.in_cols], prow[f.cols.z_cols])
            pairs.append((f, b))
        self.live = LiveTick(pairs, self.pose)

    def _tick_all(self, k: int) -> tuple[dict, np.ndarray | None]:
        self.live.advance(k, self.arr)
        out = {}
        for side, (o, _zoh, _dr) in zip(self.filters, self.live.outs, strict=True):
            out[side] = {"now": o[0].copy(), "var": o[1].copy(), "commanded": o[2].copy(), "commanded_var": o[3].copy()}
        return out, self.pose.out if self.pose is not None else None

    def _positions(self, run, model, side) -> dict:
        t = _loop(run, model, side, "tikf")
        return {"now": t["y"], "var": t["var"], "commanded": t["y_commanded"], "commanded_var": t["var_commanded"],
                "age": t["age"], "counters": t["counters"]}


class Paper(_Filtered):
    """The paper's Algorithm 1 (a position filter: no orientation, no jaw): the newest sample to arrive used as if
    current, the previous one again on loss."""

    name = "paper"
    live = "paper"

    def _tick_positions(self, k: int) -> dict:
        out = {}
        for side, f in self.filters.items():
            o, _age = f.advance_loop(max(k, f.k), self.arr)
            out[side] = {"now": o[0].copy(), "var": o[1].copy()}
        return out

    def _positions(self, run, model, side) -> dict:
        t = _loop(run, model, side, "paper")
        return {"now": t["y"], "var": t["var"]}


class Zoh(_Filtered):
    """What a display without an estimator shows: the newest sample received (its orientation and jaw too)."""

    name = "zoh"
    live = "zoh"
    pose_estimates = ("zoh",)

    def _tick_positions(self, k: int) -> dict:
        out = {}
        for side, f in self.filters.items():
            o, _age = f.advance_loop(max(k, f.k), self.arr)
            out[side] = {"now": o[0].copy()}
        return out

    def _positions(self, run, model, side) -> dict:
        return {"now": _loop(run, model, side, "zoh")["y"]}


class DeadReckoner(_Builtin):
    """The newest sample plus the master's motion since its own tick (``now``) or since its echo (``commanded``),
    through the position model's static gain; orientation and jaw the same way through the maps' static part."""

    name = "dr"
    pose_estimates = ("dr",)

    def _start_positions(self, trial: TrialInfo) -> None:
        mrow, prow = (np.asarray(r, dtype=np.float64) for r in (trial.initial_mtm, trial.initial_psm))
        self.dr = {}
        for side in self.sides:
            pos = self.model.instruments[side].position
            cols = Columns.of(pos)
            a = Arrays.of(pos)
            raws = np.zeros((int(trial.n_samples), cols.in_cols.size))
            raws[0] = mrow[cols.in_cols]
            self.dr[side] = {"cols": cols, "gain": a.static_gain(rate_hz=pos.rate_hz)[:, a.is_delta],
                             "delta": a.is_delta, "raws": raws, "best": (0, 0), "z": prow[cols.z_cols].copy()}

    def on_command(self, seq: int, row) -> None:
        super().on_command(seq, row)
        for d in self.dr.values():
            if 0 <= seq < d["raws"].shape[0]:
                d["raws"][seq] = np.asarray(row, dtype=np.float64)[d["cols"].in_cols]

    def on_sample(self, sample: Sample) -> None:
        super().on_sample(sample)
        for d in self.dr.values():
            if sample.seq > d["best"][0]:
                d["best"] = (int(sample.seq), int(sample.echo))
                d["z"] = np.asarray(sample.row, dtype=np.float64)[d["cols"].z_cols].copy()

    def _tick_positions(self, k: int) -> dict:
        out = {}
        for side, d in self.dr.items():
            j, c = d["best"]
            rk, dl = d["raws"][k], d["delta"]
            if k == 0:
                now = cmd = d["z"].copy()
            else:
                now = d["z"] + d["gain"] @ (rk[dl] - d["raws"][j][dl])
                cmd = d["z"] + d["gain"] @ (rk[dl] - d["raws"][c][dl])
            out[side] = {"now": now, "commanded": cmd}
        return out

    def _positions(self, run, model, side) -> dict:
        t = _loop(run, model, side, "dr")
        return {"now": t["y"], "commanded": t["y_commanded"]}


BUILTINS = (Tikf, Paper, Zoh, DeadReckoner)  # the evaluation's order: the tables' and the JSON's
