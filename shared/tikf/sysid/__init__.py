"""System identification: how the patient-side instrument (PSM) position follows the surgeon's master (MTM).

Four model families, all MIMO with ``p`` outputs (the PSM position, metres) and ``m`` inputs (features of
:mod:`tikf.features`, by default the paired master's position increments ``mtm_*.pos.delta``):

``arx``   y[k] = Σ_{i=1..na} A_i y[k-i] + Σ_{j=0..nb-1} B_j u[k-j], full matrices, least squares.
``narx``  the ARX regressors (increment form) plus a degree-2 polynomial of a few regressors and optionally
          a random tanh layer, ridge-regularised. Comparison only: it has no exact linear state space.
``tf``    per-output MISO transfer function with a common denominator, initialised by least squares and
          refined by output-error (simulation-error) minimisation; realised as a state space.
``ss``    linear state space identified by a subspace method (N4SID) on output increments, integrated.

Notation and conventions used throughout:

* ``d[k] = y[k] - y[k-1]`` is the output increment. JIGSAWS masters are clutched, so absolute master
  positions drift against the instrument while increments map consistently; the ``ss``, ``tf`` and
  ``narx`` families (and ``arx`` with its default ``form="increment"``) model ``d`` and integrate it.
* Every trial is taken to be *at rest* before its first sample (its first kinematic row repeated), so
  increment features are zero there and the output equals ``y[0]``. ``predict_one_step`` and ``simulate``
  use this history for their first samples; fitting only uses samples with a genuine history inside one
  trial (regressions are concatenated per trial, never across trial boundaries).
* Fit figures are :func:`tikf.metrics.fit_percent` (NRMSE fit %, averaged over the axes) on whole trials.

Exported models (:meth:`to_state_space`) follow :mod:`tikf.model` exactly::

    x[k] = A x[k-1] + B u[k] + w,   y[k] = C x[k] + v,   C = [I_p 0]

Their state is a linear function of the recent measured data, ``x[k] = M φ[k]`` with
``φ[k] = [y[k]; y[k-1]; …; y[k-W]; u[k]; …; u[k-W+1]]``; ``M`` and ``W`` are stored in
``extra["state_map"]``. The first state block is ``y[k]`` and every other block (output increments, past
inputs, subspace states) is zero when the arm is at rest, so ``x0 = C⁺ y0`` is the at-rest state at
``y0`` (exactly the state ``simulate`` starts from, for increment inputs). The one-step prediction of an
exported model, :func:`state_space_one_step` = ``C (A M φ[k-1] + B u[k])``, equals the family's own.
Q is the covariance of the one-step state residuals x[k] − A x[k-1] − B u[k] on the training trials
(made PSD); R is the robust high-frequency estimate of :func:`measurement_noise`. Outputs are named per
axis (``psm_right.pos.x`` …); ``output="psm_left.pos+psm_right.pos"`` identifies both instruments jointly.

Orientation and jaw (:mod:`tikf.sysid.pose`): how each instrument's rotation and jaw follow its master's rotation
and grip, predicted from an anchor (a received instrument sample) — families compared on held-out users by their
residual in degrees h ticks ahead, the best exported as an ``OrientationMap`` / ``JawMap`` (:mod:`tikf.model`) with
a variance ``r + q·h``. :func:`run_sysid` identifies per instrument (``arm="both"``: each instrument
that moves and that a master explains) its position model, orientation map and jaw map and exports one
``tikf.model/2`` :class:`tikf.model.Model`.

Entry points: :func:`detect_pairing`, :func:`identify`, :func:`evaluate`, :func:`compare`,
:func:`report_table`, :func:`run_sysid` (``tikf sysid``), :func:`loo_models` (one instrument's position) and
:func:`loo_full_models` (whole v2 models), :func:`identify_pose`; the figures are
:func:`tikf.plots.plot_comparison` and :func:`tikf.plots.plot_pose`.

Modules: ``common`` (names, output columns, lag matrices, least squares, checks, pairing), ``noise`` (R),
``statespace`` (exported models on measured data), ``families/`` (``base``, ``arx``, ``narx``, ``tf``, ``ss``),
``scores`` (fit figures), ``pose`` (orientation and jaw), ``validate`` (identify, compare, run_sysid, loo_models,
loo_full_models), ``report`` (the tables).
"""

from tikf.sysid.common import AXES, EXPORTABLE, FAMILIES, MASTERS, R_FLOOR, detect_pairing, output_columns, output_names
from tikf.sysid.families import ARX, NARX, SS, TF, Family, make_family
from tikf.sysid.noise import measurement_noise
from tikf.sysid.pose import identify_pose
from tikf.sysid.report import report_table
from tikf.sysid.scores import evaluate
from tikf.sysid.statespace import state_space_one_step, state_space_simulate
from tikf.sysid.validate import compare, identify, loo_full_models, loo_models, run_sysid

__all__ = [
    "ARX", "AXES", "EXPORTABLE", "FAMILIES", "MASTERS", "NARX", "R_FLOOR", "SS", "TF", "Family", "compare",
    "detect_pairing", "evaluate", "identify", "identify_pose", "loo_full_models", "loo_models", "make_family",
    "measurement_noise", "output_columns", "output_names", "report_table", "run_sysid", "state_space_one_step",
    "state_space_simulate",
]
