"""What can be fitted: the models, their parameters and units, the fit's constants and
errors, and parameter values read from text (units via :mod:`core.units`)."""
from __future__ import annotations

from core.units import UnitError, parse_quantity

#: Physical parameters of every model, in report order.
MODEL_PARAMS: dict[str, tuple[str, ...]] = {
    "sdves": ("a", "k", "c", "tau", "w", "b", "u_c"),
    "kv": ("k", "c"),
    "maxwell": ("k", "c"),
    "sls": ("k_s", "k_m", "c_m"),
    "plm": ("a", "k", "b", "G", "beta", "theta_min", "theta_max", "u_c"),
}

#: SI unit of every parameter (per model, since k differs).
PARAM_UNITS: dict[str, dict[str, str]] = {
    "sdves": {"a": "1", "k": "N/m^a", "c": "N·s/m", "tau": "s", "w": "1", "b": "1",
              "u_c": "m"},
    "kv": {"k": "N/m", "c": "N·s/m"},
    "maxwell": {"k": "N/m", "c": "N·s/m"},
    "sls": {"k_s": "N/m", "k_m": "N/m", "c_m": "N·s/m"},
    "plm": {"a": "1", "k": "N/m^a", "b": "1", "G": "N/m", "beta": "1", "theta_min": "s",
            "theta_max": "s", "u_c": "m"},
}

#: u_c held fixed when the caller does not say (Table II set 1a), m.
DEFAULT_U_C = 2.6e-3
#: PLM: the longest relaxation time held when the caller does not say (s): beyond every
#: run, where the data cannot tell it from an elastic term.
DEFAULT_THETA_MAX = 1e5
#: Models whose u_c is always held (only a prefactor times u_c^(−b) is identifiable).
HOLDS_U_C = ("sdves", "plm")

TARGETS = ("force", "strain")
LOG_SPAN = 35.0           # ± range of the log-amplitude coordinates around the data scale
FD_STEP = 1e-6            # forward-difference step in internal coordinates (optimiser)
FD_STEP_CENTRAL = 1e-4    # central-difference step (covariance at the optimum)


class FitError(ValueError):
    """A fit that cannot be set up or run (bad model, parameter, trace or bound)."""


def check_model(model: str) -> None:
    """FitError unless ``model`` is one of :data:`MODEL_PARAMS`."""
    if model not in MODEL_PARAMS:
        raise FitError(f"unknown model {model!r}; choose one of {', '.join(MODEL_PARAMS)}")


def normalise_dict(d: object, model: str, what: str) -> dict:
    """``d`` (None, or a dict of parameter → value of ``model``) as a new dict; FitError
    naming ``what`` for anything else or an unknown parameter."""
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise FitError(f"{what} must be a dict of parameter → value, got {type(d).__name__}")
    bad = [k for k in d if k not in MODEL_PARAMS[model]]
    if bad:
        raise FitError(f"{what}: unknown parameter(s) {', '.join(map(repr, bad))} for model "
                       f"{model!r}; its parameters are {', '.join(MODEL_PARAMS[model])}")
    return dict(d)



#: The dimension (a key of ``core.units.UNITS``) each parameter is read in.
PARAM_DIMENSION = {"u_c": "length", "tau": "time", "a": "number", "b": "number", "w": "number",
                   "k": "prefixed", "c": "prefixed", "k_s": "prefixed", "k_m": "prefixed",
                   "c_m": "prefixed", "G": "prefixed", "beta": "number",
                   "theta_min": "time", "theta_max": "time"}


def parse_param_value(name: str, text: str) -> float:
    """A parameter value from text, in SI: lengths (u_c) take m, cm, mm, um/µm, nm; τ, θ_min,
    θ_max take s, ms, min, h; a, b, w, β are plain numbers; k, c, G (N/m^a, N·s/m, N/m)
    plain numbers, optionally with an SI prefix k, M, G, T as in Table II ("2.73G"). A bare
    number is SI.

    Raises FitError naming the parameter and the accepted units.
    """
    dimension = PARAM_DIMENSION.get(name)
    if dimension is None:
        raise FitError(f"unknown parameter {name!r}; known: {', '.join(PARAM_DIMENSION)}")
    try:
        return parse_quantity(str(text).strip(), dimension, name=name, bare_si=True)
    except UnitError as exc:
        raise FitError(str(exc)) from None
