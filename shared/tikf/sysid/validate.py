"""Identification and validation: fit one family, compare families on held-out users, export a model."""

from __future__ import annotations

import re
import time

import numpy as np

from tikf.data.columns import psm_arm
from tikf.errors import ConfigError
from tikf.metrics import summarize
from tikf.model import StateSpaceModel
from tikf.sysid.common import EXPORTABLE, FAMILIES, check_inputs, check_trials, default_inputs, output_names
from tikf.sysid.families import REGISTRY, Family, make_family
from tikf.sysid.scores import evaluate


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
    """The identified output of ``arm``: ``psm_<arm>.pos``, or both instruments for ``"both"``."""
    try:
        return "psm_left.pos+psm_right.pos" if arm == "both" else f"{psm_arm(arm)}.pos"
    except ValueError as e:
        raise ConfigError(f"arm must be 'left', 'right' or 'both', not {arm!r}") from e


def run_sysid(trials, arm: str = "right", families=FAMILIES, inputs=None, export_family: str = "best",
              test_users=None, orders: dict | None = None) -> tuple[dict, StateSpaceModel]:
    """Compare the families and export one model of ``psm_<arm>.pos``: ``(report, StateSpaceModel)``.

    ``inputs=None`` uses the detected paired master's ``pos.delta``. ``export_family="best"`` exports the
    exportable family with the best leave-one-user-out one-step fit (fitted on all ``trials``); any of
    ``arx``/``tf``/``ss`` can be forced. The model's ``fit`` holds that family's validation figures and
    ``extra`` the pairing, orders and state map. ``arm="both"`` identifies one joint model of both
    instruments (output ``psm_left.pos+psm_right.pos``, 6 outputs, both paired masters' increments in).
    """
    output = _arm_output(arm)
    trials = check_trials(trials)
    families = [families] if isinstance(families, str) else list(families)
    orders = dict(orders or {})
    export_family = export_family or "best"
    if export_family != "best" and export_family not in EXPORTABLE:
        raise ConfigError(f"export family must be 'best' or one of {', '.join(EXPORTABLE)}, not "
                          f"{export_family!r}")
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


def loo_models(trials, arm: str = "right", family: str | None = "arx", inputs=None,
               orders: dict | None = None) -> dict[str, StateSpaceModel]:
    """Leave-one-user-out exported models: ``{user: model fitted on all other users' trials}``.

    For evaluating a filter on every user with a model that never saw that user. ``inputs=None`` detects
    the pairing on each fold's training trials; ``orders`` maps a family to its keywords as in
    :func:`compare`. Needs trials of at least two users.
    """
    trials = check_trials(trials)
    family = family or "arx"
    if family not in EXPORTABLE:
        raise ConfigError(f"family {family!r} cannot be exported; use one of {', '.join(EXPORTABLE)}")
    output = _arm_output(arm)
    users = sorted({t.user for t in trials})
    if len(users) < 2:
        raise ConfigError(f"leave-one-user-out models need trials of two or more users (found "
                          f"{','.join(users) or 'none'}); identify one with `tikf sysid` and pass --model")
    models = {}
    for user in users:
        train = [t for t in trials if t.user != user]
        ins, pairing = (inputs, None) if inputs is not None else default_inputs(train, output)
        model = make_family(family, **(orders or {}).get(family, {})).fit(train, ins, output)
        models[user] = model.to_state_space(
            train, fit={"scheme": "training", "held_out_user": user},
            extra={"pairing": pairing, "held_out_user": user, "orders": model.params()})
    return models
