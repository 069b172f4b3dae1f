"""A user protocol script for the 2D rig (stress control): a creep staircase, then
oscillations like Protocol 8.

Run it with:   softrig run protocols/examples/pressure_staircase.py --rig sim-2d
               softrig run protocols/examples/pressure_staircase.py --rig sim-2d \\
                   --set step="5 kPa" --set levels=2

``protocol()`` receives ``--set`` values as keyword arguments, as given (strings with units
from the command line, numbers in SI from Python); ``as_si`` accepts both.
"""
from protocols import Protocol, Segment, as_si, pressure_hold, pressure_step, sine, stress_protocol


def protocol(step: str | float = "2.5 kPa", levels: int | str = 4, hold: str | float = "3 min",
             amplitude: str | float = "5 kPa", frequency: str | float = "1/300 Hz",
             cycles: int | str = 3) -> Protocol:
    """Creep at ``levels`` pressures ``step``, 2·``step``, … (each held ``hold``), release,
    then ``cycles`` analysed oscillations P = A·(1 − cos 2πft) after one history cycle."""
    dp = as_si(step, "pressure", key="step")
    wait = as_si(hold, "time", key="hold")
    levels = int(levels)
    segments: list[Segment] = []
    for k in range(1, levels + 1):
        segments += [pressure_step(k * dp), pressure_hold(wait, f"creep at level {k}")]
    segments += [pressure_step(0.0, "release"), pressure_hold(wait, "recovery"),
                 sine(as_si(amplitude, "pressure", key="amplitude"),
                      as_si(frequency, "frequency", key="frequency"), int(cycles),
                      history_cycles=1, name="oscillation")]
    return stress_protocol("pressure-staircase", segments,
                           title=f"creep staircase ({levels} × {dp:g} Pa) + oscillation",
                           step=dp, levels=levels, hold=wait)
