"""Identification and validation: fit one family, compare families on held-out users, export a model (position,
and with :mod:`tikf.sysid.pose` each instrument's orientation and jaw maps)."""

from __future__ import annotations

import re
import time

import numpy as np

from tikf import __version__
from tikf.data.columns import psm_arm
from tikf.errors import ConfigError
from tikf.metrics import summarize
from tikf.model import SIDES, InstrumentModel, Model, StateSpaceModel
from tikf.sysid.common import (
    EXPORTABLE,
    FAMILIES,
    MASTERS,
    check_inputs,
    check_trials,
    default_inputs,
    detect_pairing,
    output_names,
)
from tikf.sysid.families import REGISTRY, Family, make_family
from tikf.sysid.pose import HORIZON_TICKS, identify_pose
from tikf.sysid.scores import evaluate

PAIRING_MIN_R2 = 0.5  # with --arm both, an instrument no master explains better than this is left out


def identify(trials, family: str = "arx", inputs=None, output: str = "psm_right.pos", **orders) -> Family:
    """Fit one family on ``trials``; ``inputs=None`` uses the detected paired master's ``pos.delta``."""
    trials = check_trials(trials)
    if inputs is None:
        inputs, _ = default_inputs(trials, output)
    return make_family(family, **orders).fit(trials, inputs, output)


def _run_fold(train, test, families, inputs, output, orders) -> dict:
    res = {}
    for fam in families:
        model = make_family(fam, **orders.get(fam, {})).fit(train, inputs, output)
        t0 = time.perf_counter()
        ev = evaluate(model, test)
        ev["fit_s"] = model.fit_s
        ev["eval_s"] = time.perf_counter() - t0
        ev["params"] = model.params()
        res[fam] = ev
    return res


def compare(trials, families=FAMILIES, inputs=None, output: str = "psm_right.pos", test_users=None,
            orders: dict | None = None, louo: bool = True) -> dict:
    """Compare model families on independent trials; returns a JSON-serialisable report.

    Leave-one-user-out (fit on all other users, test on the held-out user's trials; figures averaged over
    the held-out users) — or leave-one-trial-out when the trials come from a single user — and, when
    ``test_users`` is given (e.g. ``"B"`` or ``["B", "C"]``), that train/test split too. Both one-step-ahead
    and free-run fit %. ``orders`` maps a family to its keyword arguments, e.g. ``{"arx": {"na": 3}}``.
    """
    t_start = time.perf_counter()
    trials = check_trials(trials)
    families = [families] if isinstance(families, str) else list(families)
    for fam in families:
        if fam not in REGISTRY:
            raise ConfigError(f"unknown model family {fam!r}; known: {', '.join(REGISTRY)}")
    orders = dict(orders or {})
    output_names(output)
    pairing = None
    if inputs is None:
        inputs, pairing = default_inputs(trials, output)
    inputs = check_inputs(inputs)
    users = sorted({t.user for t in trials})
    report = {
        "output": output, "outputs": output_names(output), "inputs": inputs, "pairing": pairing,
        "families": families, "exportable": {f: f in EXPORTABLE for f in families},
        "orders": {f: make_family(f, **orders.get(f, {})).params() for f in families},
        "n_trials": len(trials), "n_samples": int(sum(len(t) for t in trials)), "users": users,
        "rate_hz": float(trials[0].rate_hz), "louo": None, "split": None,
    }
    if louo:
        if len(users) >= 2:
            scheme, groups = "leave-one-user-out", [(u, [t for t in trials if t.user == u]) for u in users]
        elif len(trials) >= 2:
            scheme, groups = "leave-one-trial-out", [(t.name, [t]) for t in trials]
        else:
            scheme, groups = "none", []
        folds = []
        for held, test in groups:
            names = {t.name for t in test}
            train = [t for t in trials if t.name not in names]
            folds.append({"held_out": held, "train_trials": [t.name for t in train],
                          "test_trials": [t.name for t in test],
                          "families": _run_fold(train, test, families, inputs, output, orders)})
        summary = {}
        for fam in families:
            one = [f["families"][fam]["one_step_pct"] for f in folds]
            free = [f["families"][fam]["free_run_pct"] for f in folds]
            summary[fam] = {
                "one_step_pct": float(np.mean(one)) if one else None,
                "free_run_pct": float(np.mean(free)) if free else None,
                "one_step_min": float(np.min(one)) if one else None,
                "free_run_min": float(np.min(free)) if free else None,
                "one_step_max": float(np.max(one)) if one else None,
                "free_run_max": float(np.max(free)) if free else None,
                "one_step_std": float(np.std(one)) if one else None,
                "free_run_std": float(np.std(free)) if free else None,
                "one_step_ci": summarize(one) if one else None,
                "free_run_ci": summarize(free) if free else None,
                "fit_s": float(np.mean([f["families"][fam]["fit_s"] for f in folds])) if folds else None,
            }
        report["louo"] = {"scheme": scheme, "folds": folds, "summary": summary}
    if test_users:
        tu = _user_set(test_users)
        test = [t for t in trials if t.user in tu]
        train = [t for t in trials if t.user not in tu]
        if not test or not train:
            which = "test" if not test else "training"
            raise ConfigError(f"test users {','.join(tu)} leave no {which} trials "
                              f"(users present: {','.join(users)})")
        report["split"] = {"test_users": tu, "train_users": sorted({t.user for t in train}),
                           "train_trials": [t.name for t in train], "test_trials": [t.name for t in test],
                           "families": _run_fold(train, test, families, inputs, output, orders)}
    report["elapsed_s"] = time.perf_counter() - t_start
    return report


def _user_set(users) -> list[str]:
    """``"B"``, ``"B,C"``, ``"BC"`` or ``["B", "C"]`` -> ``["B", "C"]`` (JIGSAWS users are single letters)."""
    if isinstance(users, str):
        return sorted(set(re.sub(r"[,\s]", "", users)))
    return sorted({str(u) for u in users})


def _best_exportable(report: dict, families) -> tuple[str | None, str]:
    cands = [f for f in families if f in EXPORTABLE]
    if not cands:
        return None, "no exportable family compared"
    lo = report.get("louo")
    if lo and lo["folds"]:
        key = {f: lo["summary"][f]["one_step_pct"] for f in cands}
        return max(key, key=key.get), f"best {lo['scheme']} one-step fit %"
    if report.get("split"):
        key = {f: report["split"]["families"][f]["one_step_pct"] for f in cands}
        return max(key, key=key.get), "best train/test split one-step fit %"
    return ("arx" if "arx" in cands else cands[0]), "no validation possible (single trial); default"


def _arm_output(arm: str) -> str:
    """The identified output of one instrument: ``psm_<arm>.pos``."""
    try:
        return f"{psm_arm(arm)}.pos"
    except ValueError as e:
        raise ConfigError(f"arm must be 'left', 'right' or 'both', not {arm!r}") from e


def _identify_position(trials, side: str, families, inputs, export_family: str, test_users,
                       orders: dict) -> tuple[dict, StateSpaceModel]:
    """Compare the families and export one model of ``psm_<side>.pos``: ``(report, StateSpaceModel)``."""
    output = _arm_output(side)
    report = compare(trials, families, inputs, output, test_users, orders)
    if export_family == "best":
        fam, why = _best_exportable(report, families)
        if fam is None:
            fam, why = "arx", "no exportable family compared; default arx"
    else:
        fam, why = export_family, "requested"
    model = make_family(fam, **orders.get(fam, {})).fit(trials, report["inputs"], output)
    lo = report.get("louo")
    if lo and lo["folds"] and fam in lo["summary"]:
        s = lo["summary"][fam]
        fit = {"scheme": lo["scheme"], "one_step_pct": s["one_step_pct"], "free_run_pct": s["free_run_pct"],
               "trials": [r for f in lo["folds"] for r in
                          ({"trial": x["trial"], "one_step_pct": x["one_step_pct"],
                            "free_run_pct": x["free_run_pct"]} for x in f["families"][fam]["trials"])]}
    elif report.get("split") and fam in report["split"]["families"]:
        s = report["split"]["families"][fam]
        fit = {"scheme": "split", "one_step_pct": s["one_step_pct"], "free_run_pct": s["free_run_pct"]}
    else:
        ev = evaluate(model, trials)
        fit = {"scheme": "training", "one_step_pct": ev["one_step_pct"], "free_run_pct": ev["free_run_pct"]}
    if report.get("split") and fam in report["split"]["families"]:
        s = report["split"]["families"][fam]
        fit["split"] = {"test_users": report["split"]["test_users"], "one_step_pct": s["one_step_pct"],
                        "free_run_pct": s["free_run_pct"]}
    ssm = model.to_state_space(trials, fit=fit, extra={"pairing": report["pairing"], "selected_by": why,
                                                       "orders": model.params()})
    A, B, C, Q, R = ssm.matrices()
    report["export"] = {"family": fam, "selected_by": why, "n_states": ssm.n_states,
                        "Q_trace": float(np.trace(Q)), "R_diag": np.diag(R).tolist(),
                        "max_abs_eig_A": float(np.max(np.abs(np.linalg.eigvals(A)))),
                        "params": model.params()}
    return report, ssm


def _sides(trials, arm: str) -> tuple[list[str], list[str]]:
    """The instruments to identify, and why any of ``both`` is left out: one that never moves, or that no master
    explains (pairing R² below PAIRING_MIN_R2)."""
    if arm != "both":
        _arm_output(arm)
        return [arm], []
    sides, warnings = [], []
    for side in SIDES:
        psm = f"psm_{side}"
        if not any(np.ptp(t.get(f"{psm}.pos"), axis=0).max() > 0 for t in trials):
            warnings.append(f"{psm}: its position never moves in these trials: not identified")
            continue
        mtm, r2 = detect_pairing(trials, psm)
        if r2[mtm] < PAIRING_MIN_R2:
            warnings.append(f"{psm}: no master explains its motion (pairing R² "
                            + ", ".join(f"{k} {v:.3f}" for k, v in r2.items()) + "): not identified")
            continue
        sides.append(side)
    if not sides:
        raise ConfigError("--arm both: no instrument to identify (" + "; ".join(warnings) + ")")
    return sides, warnings


def _master(trials, side: str, pos_report: dict) -> str:
    """The master driving ``psm_<side>``: the detected pairing, else the one master the inputs come from."""
    pairing = pos_report.get("pairing") or {}
    if pairing.get("mtm") in MASTERS:
        return pairing["mtm"]
    masters = {name.split(".")[0] for name in pos_report["inputs"]}
    return masters.pop() if len(masters) == 1 else detect_pairing(trials, f"psm_{side}")[0]


def _summary_fit(ins: InstrumentModel) -> dict:
    fit = {"position": {k: ins.position.fit.get(k) for k in ("scheme", "one_step_pct", "free_run_pct")}}
    for name, m in (("orientation", ins.orientation), ("jaw", ins.jaw)):
        if m is not None:
            h = m.horizon_ticks
            res = m.residual_deg
            i = res["h_ticks"].index(h) if h in res.get("h_ticks", []) else None
            fit[name] = {"family": m.family, "scheme": res.get("scheme"), "horizon_ticks": h,
                         "residual_deg": res[m.family][i] if i is not None and m.family in res else None}
    return fit


def _full_model(instruments: dict[str, InstrumentModel], trials, warnings: list[str], h: int,
                description: str) -> Model:
    return Model(rate_hz=float(trials[0].rate_hz), instruments=instruments, description=description,
                 training_trials=[t.name for t in trials],
                 fit={side: _summary_fit(ins) for side, ins in instruments.items()},
                 extra={"identification": "tikf.sysid", "tikf_version": __version__, "horizon_ticks": h,
                        "warnings": warnings})


def run_sysid(trials, arm: str = "both", families=FAMILIES, inputs=None, export_family: str = "best",
              test_users=None, orders: dict | None = None, pose: str = "auto", orientation: str = "best",
              jaw: str = "best", horizon_ticks: int = HORIZON_TICKS) -> tuple[dict, Model]:
    """Identify each instrument — its position model, orientation map and jaw map — and export a
    ``tikf.model/2`` :class:`~tikf.model.Model`: ``(report, model)``.

    ``arm``: ``right``, ``left`` or ``both`` (every instrument that moves and that a master explains). Position,
    per instrument exactly as before: the families compared leave-one-user-out, ``export_family="best"`` the
    exportable one with the best one-step fit (``arx``/``tf``/``ss`` can be forced), ``inputs=None`` the detected
    paired master's ``pos.delta`` (inputs given are used for every instrument). Orientation and jaw
    (:mod:`tikf.sysid.pose`): the families compared at ``horizon_ticks``, ``orientation``/``jaw`` ``"best"`` or a
    family; ``pose`` ``auto`` (trials with unusable columns left out, an instrument without any exported
    position-only, each said in ``report["warnings"]``), ``require`` (DataError instead) or ``off``.
    ``report["instruments"][side]`` holds ``position`` (the :func:`compare` report with its ``export``),
    ``orientation``, ``jaw`` and ``mtm``.
    """
    trials = check_trials(trials)
    families = [families] if isinstance(families, str) else list(families)
    orders = dict(orders or {})
    export_family = export_family or "best"
    if export_family != "best" and export_family not in EXPORTABLE:
        raise ConfigError(f"export family must be 'best' or one of {', '.join(EXPORTABLE)}, not "
                          f"{export_family!r}")
    sides, warnings = _sides(trials, arm)
    split_users = _user_set(test_users) if test_users else None
    reports, instruments = {}, {}
    for side in sides:
        pos_report, ssm = _identify_position(trials, side, families, inputs, export_family, test_users, orders)
        mtm = _master(trials, side, pos_report)
        pose_report, omap, jmap, w = identify_pose(trials, f"psm_{side}", mtm, orientation, jaw, horizon_ticks,
                                                   split_users, pose)
        warnings += w
        instruments[side] = InstrumentModel(arm=side, mtm=mtm, position=ssm, orientation=omap, jaw=jmap)
        reports[side] = {"mtm": mtm, "position": pos_report, "orientation": pose_report["orientation"],
                         "jaw": pose_report["jaw"]}
    desc = "; ".join(f"psm_{s} from {i.mtm}: position {i.position.family}, orientation "
                     f"{i.orientation.family if i.orientation else 'none'}, jaw {i.jaw.family if i.jaw else 'none'}"
                     for s, i in instruments.items())
    model = _full_model(instruments, trials, warnings, horizon_ticks, desc)
    report = {"arm": arm, "sides": sides, "rate_hz": float(trials[0].rate_hz), "n_trials": len(trials),
              "users": sorted({t.user for t in trials}), "horizon_ticks": horizon_ticks, "warnings": warnings,
              "instruments": reports}
    return report, model


def _loo_position(train, user: str, side: str, family: str, inputs, orders: dict | None) -> StateSpaceModel:
    """The exported position model of ``psm_<side>`` fitted on ``train`` (the fold without ``user``)."""
    output = _arm_output(side)
    ins, pairing = (inputs, None) if inputs is not None else default_inputs(train, output)
    model = make_family(family, **(orders or {}).get(family, {})).fit(train, ins, output)
    return model.to_state_space(train, fit={"scheme": "training", "held_out_user": user},
                                extra={"pairing": pairing, "held_out_user": user, "orders": model.params()})


def _loo_users(trials, family: str | None) -> tuple[list, str, list[str]]:
    trials = check_trials(trials)
    family = family or "arx"
    if family not in EXPORTABLE:
        raise ConfigError(f"family {family!r} cannot be exported; use one of {', '.join(EXPORTABLE)}")
    users = sorted({t.user for t in trials})
    if len(users) < 2:
        raise ConfigError(f"leave-one-user-out models need trials of two or more users (found "
                          f"{','.join(users) or 'none'}); identify one with `tikf sysid` and pass --model")
    return trials, family, users


def loo_models(trials, arm: str = "right", family: str | None = "arx", inputs=None,
               orders: dict | None = None) -> dict[str, StateSpaceModel]:
    """Leave-one-user-out exported position models of one instrument: ``{user: model fitted on all other users'
    trials}``.

    For evaluating a filter on every user with a model that never saw that user. ``inputs=None`` detects
    the pairing on each fold's training trials; ``orders`` maps a family to its keywords as in
    :func:`compare`. Needs trials of at least two users. Both instruments: :func:`loo_full_models`.
    """
    if arm == "both":
        raise ConfigError("loo_models gives one instrument's position model; for both use loo_full_models")
    _arm_output(arm)
    trials, family, users = _loo_users(trials, family)
    return {user: _loo_position([t for t in trials if t.user != user], user, arm, family, inputs, orders)
            for user in users}


def loo_full_models(trials, arms=("right", "left"), family: str | None = "ss", inputs=None,
                    orders: dict | None = None, orientation: str = "frame", jaw: str = "dynamic",
                    horizon_ticks: int = HORIZON_TICKS, pose: str = "auto") -> dict[str, Model]:
    """Leave-one-user-out ``tikf.model/2`` models: ``{user: Model fitted on all other users' trials}``.

    Per instrument of ``arms``: its position model exactly as :func:`loo_models` gives it, and its orientation and
    jaw maps of the families ``orientation``/``jaw`` (``"best"``: chosen by leave-one-user-out among the training
    users only) fitted on the same trials; ``pose`` as in :func:`run_sysid` (its warnings in ``extra``).
    """
    arms = [arms] if isinstance(arms, str) else list(arms)
    for side in arms:
        if side not in SIDES:
            raise ConfigError(f"arms must be 'left' and/or 'right', not {side!r}")
    trials, family, users = _loo_users(trials, family)
    models = {}
    for user in users:
        train = [t for t in trials if t.user != user]
        instruments, warnings = {}, []
        for side in arms:
            ssm = _loo_position(train, user, side, family, inputs, orders)
            mtm = _master(train, side, {"pairing": ssm.extra.get("pairing"), "inputs": ssm.inputs})
            _, omap, jmap, w = identify_pose(train, f"psm_{side}", mtm, orientation, jaw, horizon_ticks,
                                             mode=pose, validate="best" in (orientation, jaw))
            warnings += w
            instruments[side] = InstrumentModel(arm=side, mtm=mtm, position=ssm, orientation=omap, jaw=jmap)
        model = _full_model(instruments, train, warnings, horizon_ticks, f"leave-one-user-out: without user {user}")
        models[user] = model.model_copy(update={"extra": {**model.extra, "held_out_user": user}})
    return models
