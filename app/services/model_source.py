"""Which model and parameters the live overlay uses, and where they came from.

A model source is one of
  * a Table II preset name ("1a", "3c", … see ``models.PRESETS``; suspect rows warn),
  * a ``fit.json`` written by ``softrig fit``: its SDVES fit, else its PLM fit, with the
    covariance, the force offset and the model discrepancy (``FIT.json#plm`` chooses the
    PLM fit of a file holding both),
  * a run folder holding a fit (its ``fit.json``, else the last record of ``live_fits.jsonl``),
  * ``"packing"`` on a simulated rig: the simulated packing's own parameters (the truth).

Without a source: on a simulated rig the packing's parameters; on a real rig the latest fit
recorded for that rig under the runs folder, else the protocol's literature preset with a
visible note. The simulated packing never changes with the overlay's choice.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import models
from core.jsonio import to_jsonable
from drivers.rig import SimSettings
from models.prediction import STREAMING, FittedModel
from models.sensitivities import covariance_matrix

__all__ = ["ModelChoice", "ModelSourceError", "resolve_model", "recent_fits", "FitRecord",
           "choice_from_fit_file", "choice_from_preset", "packing_params", "default_preset"]

SDVES_FIELDS = tuple(models.SDVESParams.__dataclass_fields__)


class ModelSourceError(ValueError):
    """A model source that cannot be used (names the source and what to do)."""


@dataclass
class ModelChoice:
    """The overlay's model and parameters with their uncertainty and provenance.

    Attributes:
        params: SDVES parameters (SI), or None for a PLM fit; cov: 7×7 covariance in
            ``SENSITIVITY_PARAMS`` order (None: no uncertainty known) — SDVES only;
            source: what was chosen (kind, name or path, run and rig of a fit); note: one
            line for the user; fitted: the predictor (:class:`models.prediction.FittedModel`:
            model, parameters, covariance factor, force offset, discrepancy, the fitted
            protocols); built from ``params`` when not given.
    """

    params: models.SDVESParams | None
    cov: np.ndarray | None
    source: dict = field(default_factory=dict)
    note: str = ""
    fitted: FittedModel | None = None

    def __post_init__(self) -> None:
        if self.fitted is None:
            if self.params is None:
                raise ValueError("a model choice needs SDVES parameters or a fitted model")
            self.fitted = FittedModel("sdves", self.params.as_dict())

    @property
    def predictor(self) -> FittedModel:
        assert self.fitted is not None
        return self.fitted

    def metadata(self) -> dict:
        """Plain-JSON record for the run's metadata."""
        fm = self.predictor
        return to_jsonable({"source": self.source, "note": self.note, "model": fm.model,
                            "params": (self.params.as_dict() if self.params is not None
                                       else fm.params),
                            "cov_order": list(SDVES_FIELDS) if fm.model == "sdves"
                            else fm.free,
                            "cov": (self.cov if fm.model == "sdves" else
                                    (None if fm.factor is None else fm.factor @ fm.factor.T)),
                            "free": fm.free,
                            "cov_factor": fm.factor, "offset": fm.offset,
                            "discrepancy": fm.discrepancy, "fitted_protocols": fm.protocols})


@dataclass
class FitRecord:
    """A fit found under a runs folder: its file, the run it was fitted on, that run's rig."""

    path: Path
    run: Path
    rig: str
    mtime: float


def packing_params(sim: SimSettings | None) -> models.SDVESParams | None:
    """The SDVES parameters of a rig's simulated packing (its ``[sim]`` table; None for a
    real rig, and for a simulated packing whose truth is not SDVES, e.g. the lab-like
    rigs)."""
    if sim is None or sim.params is None or sim.truth != "sdves":
        return None
    return models.params_from_spec(sim.params)


def choice_from_preset(name: str) -> ModelChoice:
    """A Table II preset (no covariance); suspect rows say so in the note."""
    try:
        params = models.preset(name)
    except KeyError as exc:
        raise ModelSourceError(str(exc.args[0])) from None
    info = models.PRESET_INFO[name]
    return ModelChoice(params, None, {"kind": "preset", "name": name,
                                      "provenance": info.describe()},
                       f"preset {name}: {info.describe()}")


def _fit_dict_choice(fit: dict, source: dict, what: str) -> ModelChoice:
    """The choice of one fit (a FitResult's dict or a live-fit record, SDVES by default)."""
    model = fit.get("model", "sdves")
    if model not in STREAMING:
        raise ModelSourceError(f"{what}: a {model} fit cannot drive the live overlay (SDVES "
                               "or PLM fits can)")
    try:
        fitted = FittedModel.from_fit({**fit, "model": model})
    except ValueError as exc:
        raise ModelSourceError(f"{what}: {exc}") from None
    params = cov = None
    if model == "sdves":
        params = models.SDVESParams(**{k: fitted.params[k] for k in SDVES_FIELDS})
        if fit.get("cov") is not None and fit.get("free"):
            try:
                cov = covariance_matrix(fit["free"], fit["cov"])
            except ValueError as exc:
                raise ModelSourceError(f"{what}: {exc}") from None
    source = {**source, "model": model}
    note = f"{model.upper()} fit {what}" + ("" if fitted.factor is not None
                                             else " (no covariance: the band is 0)")
    return ModelChoice(params, cov, source, note, fitted)


def choice_from_fit_file(path: str | Path) -> ModelChoice:
    """The SDVES fit of a ``softrig fit`` output file, else its PLM fit; ``FILE#plm`` (or
    ``#sdves``) chooses."""
    text = str(path)
    wanted = None
    if "#" in Path(text).name:
        text, wanted = text.rsplit("#", 1)
    path = Path(text)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelSourceError(f"cannot read the fit file {path}: {exc}") from None
    fits = data.get("models", {}) if isinstance(data, dict) else {}
    name: str | None = wanted
    if name is not None and name not in fits:
        raise ModelSourceError(f"{path} holds no {name} fit (it holds "
                               f"{', '.join(fits) or 'none'})")
    if name is None:
        name = next((m for m in ("sdves", "plm") if m in fits), None)
    if name is None:
        raise ModelSourceError(f"{path} holds no SDVES or PLM fit (run `softrig fit --model "
                               "sdves` or `--model plm`)")
    runs = data.get("runs", [])
    fit = {"model": name, **fits[name]}
    on = ", ".join(map(str, runs))
    return _fit_dict_choice(fit, {"kind": "fit", "path": str(path), "runs": runs,
                                  "rms": fit.get("rms")}, f"{path} (on {on})")


def _last_live_fit(path: Path) -> dict | None:
    last = None
    for line in path.read_text().splitlines():
        if line.strip():
            try:
                last = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
    return last


def _choice_from_run(folder: Path) -> ModelChoice:
    if (folder / "fit.json").exists():
        return choice_from_fit_file(folder / "fit.json")
    live = folder / "live_fits.jsonl"
    if live.exists():
        rec = _last_live_fit(live)
        if rec is not None:
            return _fit_dict_choice(rec, {"kind": "live fit", "path": str(live),
                                          "runs": [str(folder)], "time": rec.get("time")},
                                    f"{live} (live fit at t = {rec.get('time')} s)")
    raise ModelSourceError(f"run folder {folder} holds no fit: run `softrig fit {folder}` "
                           "first, or pass a preset name or a fit.json")


def _rig_of_run(folder: Path) -> str | None:
    try:
        meta = json.loads((folder / "metadata.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    rig = meta.get("rig", {}) if isinstance(meta, dict) else {}
    return rig.get("name") if isinstance(rig, dict) else None


def recent_fits(rig_name: str, runs_dir: str | Path = "runs", limit: int = 20) -> list[FitRecord]:
    """Fits (``fit.json``) under ``runs_dir`` of runs recorded on the rig ``rig_name``, newest
    first. A missing folder gives an empty list."""
    base = Path(runs_dir)
    if not base.is_dir():
        return []
    found = []
    for fit in base.glob("*/fit.json"):
        if _rig_of_run(fit.parent) == rig_name:
            found.append(FitRecord(fit, fit.parent, rig_name, fit.stat().st_mtime))
    found.sort(key=lambda r: r.mtime, reverse=True)
    return found[:limit]


def default_preset(protocol: Any) -> str:
    """The literature preset of a protocol (``models.PROTOCOL_PRESET``; never a suspect row)."""
    number = protocol.params.get("number") if hasattr(protocol, "params") else None
    fallback = "1a" if protocol.control == "strain" else "2d-6d"
    return models.PROTOCOL_PRESET.get(number, fallback) if isinstance(number, int) else fallback


def resolve_model(spec: str | None, rig_name: str, sim: SimSettings | None, protocol: Any,
                  runs_dir: str | Path = "runs") -> ModelChoice:
    """The overlay's parameters for ``spec`` (see the module docstring for the rules).

    Raises ModelSourceError naming the source for an unknown preset, an unreadable file, a
    fit without SDVES parameters or a run folder without a fit.
    """
    packing = packing_params(sim)
    if spec is None:
        if packing is not None:
            return ModelChoice(packing, None, {"kind": "simulated packing"},
                               "the simulated packing's own parameters (the truth); pass "
                               "--model to compare with a fit or a preset")
        fits = recent_fits(rig_name, runs_dir)
        if fits:
            choice = choice_from_fit_file(fits[0].path)
            choice.source["default"] = "latest fit of this rig"
            choice.note = f"latest fit of rig {rig_name}: {choice.note}"
            return choice
        name = default_preset(protocol)
        choice = choice_from_preset(name)
        choice.source["default"] = "no fit of this rig found"
        choice.note = (f"no fit of rig {rig_name} under {runs_dir}: using the LITERATURE value "
                       f"{choice.note}")
        return choice
    if spec == "packing":
        if packing is None:
            raise ModelSourceError(f"--model packing: rig {rig_name} is not simulated")
        return ModelChoice(packing, None, {"kind": "simulated packing"},
                           "the simulated packing's own parameters (the truth)")
    path = Path(spec.rsplit("#", 1)[0]) if "#" in Path(spec).name else Path(spec)
    if path.is_dir():
        return _choice_from_run(path)
    if path.suffix == ".json" or path.exists():
        if not path.exists():
            raise ModelSourceError(f"--model {spec}: no such file")
        return choice_from_fit_file(spec)
    if spec in models.PRESETS:
        return choice_from_preset(spec)
    from core.validate import closest

    hint = closest(spec, list(models.PRESETS) + ["packing"])
    raise ModelSourceError(f"--model {spec!r} is neither a preset, a fit.json nor a run "
                           f"folder" + (f"; did you mean {hint!r}?" if hint else "")
                           + f" (presets: {', '.join(models.PRESETS)})")
