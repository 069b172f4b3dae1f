"""Fitting SDVES and the classic models (Kelvin–Voigt, Maxwell, SLS) to measured traces.

    result = fit_model("sdves", [Trace(t, u, F)], fixed={"tau": 1500.0})
    print(result.report())

Units are SI throughout: t in s, displacement u in m (compression positive), force F in N;
parameters as in :class:`models.SDVESParams` (k in N/m^a, c in N·s/m, τ in s, u_c in m) and
for the classic models k in N/m, c in N·s/m.

What is fitted
--------------
* ``target="force"`` (default): the model force computed from the measured displacement is
  compared with the measured force (strain control; also the paper's consistency check for
  stress control, Fig. 6d–e).
* ``target="strain"``: for a stress-controlled run the displacement predicted by the inverse
  SDVES (:func:`models.displacement_from_force`) from the imposed force is compared with the
  measured displacement (residuals in m). SDVES only.

Several traces fitted together share one parameter set (joint fit). Residuals are unweighted
by default; traces can be weighted by their own noise level (``weights="noise"``: 1/σ̂ per
trace with σ̂ a robust estimate from second differences of the measured signal, independent
of the fit), which is the default when force and strain targets are mixed.

Identifiability
---------------
The SDVES force depends on c and u_c only through c·u_c^(−b): u_c is always held fixed (default
2.6 mm, Table II set 1a) and the reported c belongs to that u_c; the identifiable combination
``c_eff = c·u_c^(−b)`` (N·s·m^(−1−b)) is reported with its standard error as well.

Coordinates, bounds and Jacobian
--------------------------------
The optimiser works in internal coordinates that are well scaled and weakly correlated:
ln K with K = k·u_ref^a (the elastic force at a reference displacement u_ref of the data) and
a; ln C with C = c·(u_ref/u_c)^b (the viscous prefactor at u_ref) and b; ln τ; w (linear).
The classic models use ln k, ln c. u_ref is the geometric mean of the positive displacements
weighted by the squared measured force. Box bounds apply in these coordinates (default: a in
[0.1, 12], b in [0, 12], w in [−50, 50], τ from half the median sample step to 100× the longest
trace, ln K, ln C, ln k, ln c within ±35 of the data's own scale); user bounds are given in
physical units; bounding k (or c) of SDVES makes its coordinate plain ln k (ln c).
The Jacobian is analytic in the amplitude-like coordinates (elastic and viscous parts of the
force are returned by the kernel) and by finite differences only for τ and w (SDVES, 2 extra
evaluations per Jacobian) and τ_M (Maxwell, SLS: 1); strain targets use finite differences
throughout. Standard errors use a central-difference Jacobian at the optimum.
The fit decimates nothing: every sample of a Trace enters it (run folders longer than
``--max-samples`` reach it as block means, see the run-trace reader of the app).

Initial values come from a grid over the nonlinear parameters (a, b, τ, w for SDVES; τ_M for
Maxwell and SLS) on which the amplitudes (k, c) are solved exactly by non-negative linear least
squares; ``multistart`` extra starts use the next-best grid points and seeded random jitter.

Uncertainties and diagnostics
-----------------------------
cov = s²·(JᵀJ)⁻¹ with s² = RSS/(n − p) and J the (weighted) Jacobian at the optimum, mapped
to physical parameters with the delta method. Warnings: parameter at a bound, ill-conditioned
Jacobian (condition number of the column-normalised J above 1e8, or a correlation above
0.999), correlated residuals (Durbin–Watson below 1.5 on any trace: the standard errors are
then too small, roughly by the AR(1) factor √((1+ρ)/(1−ρ)) that is quoted), no convergence.
AIC = n·ln(RSS/n) + 2(p+1), BIC = n·ln(RSS/n) + (p+1)·ln n (Gaussian likelihood, the noise
variance counted as a parameter); compare them only between fits of the same data and weights.

Contact convention of the classic models: they see the compression max(u, 0) (a plate off the
packing does not stretch it); SDVES gets u as measured (its kernel handles u <= 0 itself).

Options: ``offsets=True`` adds a constant offset of the measured signal per trace (the force
sensor's tare error; on 3·10^5 samples a 50 µN offset is many standard errors); strain
targets set imposed forces within 5 noise σ̂ of zero to 0 (``Trace.force_floor``), because the
inverse displacement (F/k)^(1/a) reacts violently to pressure noise around a zero setpoint.
Run folders are read as traces by the app (``softrig fit``; history-only steps masked out of
the residual but kept in the memory).

The implementation lives in :mod:`models.fitting`, one module per job: ``spec`` (models,
parameters, units of parameter values), ``traces`` (Trace, noise level), ``evaluate`` (model
force/displacement), ``problem`` (internal coordinates, residuals, Jacobians), ``start``
(start values), ``optimise`` (the fit, standard errors, diagnostics) and ``results``
(FitResult, its report and strict JSON, the comparison table). This module is its API.
"""
from __future__ import annotations

from .fitting.evaluate import inverse_prediction, model_displacement, model_force
from .fitting.optimise import fit_model, fit_models
from .fitting.results import FitResult, comparison_table
from .fitting.spec import DEFAULT_U_C, MODEL_PARAMS, PARAM_UNITS, FitError, parse_param_value
from .fitting.traces import Trace, force_floor, noise_sigma

__all__ = ["Trace", "FitResult", "FitError", "fit_model", "fit_models", "comparison_table",
           "model_force", "model_displacement", "inverse_prediction", "MODEL_PARAMS",
           "PARAM_UNITS", "force_floor", "DEFAULT_U_C", "parse_param_value", "noise_sigma"]
