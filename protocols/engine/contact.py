"""The paper's initialisation of a strain-controlled run: find where the plate touches the
packing (approach, indent, dwell, return; ``cycles`` times; then let the packing relax), with
the force and the stage watched throughout like in any other motion of the run."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..plan import ContactSearch
from .result import Trip
from .safety import LimitTripped

if TYPE_CHECKING:
    from .strain_control import StrainControl

__all__ = ["find_contact", "contact_from_approach"]


def find_contact(control: StrainControl, height: float) -> tuple[float, dict[str, Any]]:
    """Approach at ``rate · height`` until the force exceeds the threshold, indent, dwell,
    return to the start; ``cycles`` times; then relax. Each approach's contact is the zero of
    a power law k (z − z_c)^a fitted to the approach force between the noise floor and the
    threshold (a threshold crossing alone lies late by the whole soft onset of a granular
    packing). The contact is the first approach's: it meets the packing at rest, while the
    later ones meet it still relaxing from the indent before (its memory delays the force's
    onset by a fraction of a mm); their spread is recorded as the consistency the paper's
    three cycles look for. Returns (the contact in m, what the search found)."""
    engine = control.engine
    search = getattr(engine.protocol, "contact", None) or ContactSearch()
    start = control.start_position
    assert start is not None, "the contact search starts from the start position"
    clock = control.clock
    found: list[float] = []
    for cycle in range(search.cycles):
        z_c = _approach(control, search.rate * height, search.threshold, search.max_travel)
        found.append(z_c)
        engine.emit_contact(cycle, z_c)
        _, hi = control.stage.travel_limits
        control.move_and_wait(min(hi, z_c + search.indent), search.rate * height)
        control.acquire_until(clock.now() + search.dwell)
        control.move_and_wait(start, search.rate * height)
    control.acquire_until(clock.now() + search.relax)
    return found[0], {"positions": found, "spread": float(np.ptp(found)),
                      "settings": search.__dict__}


def _approach(control: StrainControl, velocity: float, threshold: float,
              max_travel: float) -> float:
    stage, clock = control.stage, control.clock
    _, hi = stage.travel_limits
    control.command_move(min(hi, stage.position() + max_travel), velocity)
    z_all, f_all = [], []
    last = (clock.now(), stage.position())
    while True:
        control.engine.check_abort()
        chunk = control.read_chunk()
        now, z = clock.now(), stage.position()
        z_all.append(np.interp(chunk.t, [last[0], now], [last[1], z]))
        f_all.append(chunk.values)
        last = (now, z)
        if float(np.mean(chunk.values)) > threshold:
            control.stop_stage()
            break
        if not stage.is_moving():
            raise LimitTripped(Trip("contact", "force",
                                    f"no contact within {max_travel * 1e3:.1f} mm of approach "
                                    f"(force never above {threshold} N)", now,
                                    limit=threshold))
    return contact_from_approach(np.concatenate(z_all), np.concatenate(f_all), threshold)


def contact_from_approach(z: np.ndarray, force: np.ndarray, threshold: float) -> float:
    """Contact position from an approach: fit F = k (z − z_c)^a to the samples between five
    noise σ (σ from the first quarter of the approach, before contact) and the threshold, and
    return z_c; falls back to the first threshold crossing when the fit fails."""
    from scipy.optimize import curve_fit

    crossing = float(z[np.argmax(force > threshold)]) if np.any(force > threshold) else float(z[-1])
    quarter = max(10, force.shape[0] // 4)
    sigma = float(np.std(force[:quarter])) or 1e-12
    floor = float(np.mean(force[:quarter]))
    sel = force > floor + 5 * sigma
    if sel.sum() < 10:
        return crossing
    zs, fs = z[sel], force[sel] - floor
    z_first = float(zs[0])
    span = max(crossing - z_first, 1e-6)

    def law(zz: np.ndarray, logk: float, zc: float, a: float) -> np.ndarray:
        return np.exp(logk) * np.clip(zz - zc, 0.0, None) ** a

    try:
        a0 = 2.0
        zc0 = z_first - span
        k0 = float(fs[-1]) / max(crossing - zc0, 1e-9) ** a0
        popt, _ = curve_fit(law, zs, fs, p0=[np.log(k0), zc0, a0],
                            bounds=([-np.inf, z_first - 20 * span, 0.5],
                                    [np.inf, z_first, 10.0]), maxfev=5000)
        return float(popt[1])
    except (RuntimeError, ValueError):
        return crossing
