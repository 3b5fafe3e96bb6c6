"""The MAVLink vehicle's state machine: one phase, changed only by `transition` (pure).

A companion computer's hold on its autopilot is one `Phase`:

    GROUND --TAKEOFF--> TAKING_OFF --AIRBORNE--> READY --START--> FLYING
    READY, FLYING --TAKEN_AWAY--> RECOVERING --MODE_SENT--> ASKED --RETRY--> RECOVERING
    RECOVERING, ASKED --RECOVERED--> FLYING
    READY, FLYING, RECOVERING, ASKED --HOLD--> HOLDING --RESUME--> RECOVERING
    any --FINISH--> GROUND;  any --DEGRADE--> DEGRADED (final)
    any --LINK_LOST--> LOST --LINK_BACK--> the phase beneath (RECOVERING if it was under the agent)

A lost link does not end the flight, it hides it: while LOST the vehicle keeps the flight phase
`beneath` (the operator may order a hold meanwhile), and when messages return it goes back to
it, or takes the autopilot back (RECOVERING) if the agent was flying it. An event a phase has no
arrow for leaves it as it is. What the vehicle may send follows from the phase alone:
setpoints from the agent in `COMMANDED`, a stream of its own in `STREAMING`.
"""

from __future__ import annotations

import enum
from typing import Final

__all__ = ["COMMANDED", "STREAMING", "UNDER_AGENT", "Event", "Phase", "status_of", "transition"]


class Phase(enum.Enum):
    GROUND = "ground"  # not flown by the agent: before the takeoff, after the finish
    TAKING_OFF = "taking off"  # the takeoff sequence: flight mode, arm, climb
    READY = "ready"  # airborne at the takeoff altitude, holding until the flight starts
    FLYING = "flying"  # under the agent's command: one setpoint per tick
    RECOVERING = "recovering"  # taking the autopilot back: hold stream, mode command not sent
    ASKED = "asked"  # ... mode command sent; waiting for a heartbeat that shows the mode
    HOLDING = "holding"  # the autopilot holds position on the operator's order
    LOST = "lost"  # no message from the autopilot for LINK_TIMEOUT_S
    DEGRADED = "degraded"  # no longer ours to command: nothing is sent, for good


class Event(enum.Enum):
    TAKEOFF = "takeoff"  # the takeoff sequence begins
    AIRBORNE = "airborne"  # at the takeoff altitude (or an airborne vehicle taken over)
    START = "start"  # the flight is on
    TAKEN_AWAY = "taken away"  # a heartbeat shows a mode the agent did not ask for
    MODE_SENT = "mode sent"  # the flight-mode command went out
    RETRY = "retry"  # no answer, or no mode change: try again
    RECOVERED = "recovered"  # a heartbeat shows the flight mode
    HOLD = "hold"
    RESUME = "resume"
    FINISH = "finish"
    DEGRADE = "degrade"
    LINK_LOST = "link lost"
    LINK_BACK = "link back"


# Airborne and flown by the agent (not holding): a lost link's return takes the autopilot back.
UNDER_AGENT: Final = frozenset({Phase.READY, Phase.FLYING, Phase.RECOVERING, Phase.ASKED})
COMMANDED: Final = frozenset({Phase.READY, Phase.FLYING})  # the agent's setpoints go out
# The vehicle streams setpoints of its own (the takeoff's, or hold): PX4 leaves OFFBOARD without.
STREAMING: Final = frozenset({Phase.TAKING_OFF, Phase.READY, Phase.RECOVERING, Phase.ASKED})

_ARROWS: Final = {
    (Phase.GROUND, Event.TAKEOFF): Phase.TAKING_OFF,
    (Phase.TAKING_OFF, Event.AIRBORNE): Phase.READY,
    (Phase.READY, Event.START): Phase.FLYING,
    (Phase.READY, Event.TAKEN_AWAY): Phase.RECOVERING,
    (Phase.FLYING, Event.TAKEN_AWAY): Phase.RECOVERING,
    (Phase.RECOVERING, Event.MODE_SENT): Phase.ASKED,
    (Phase.ASKED, Event.RETRY): Phase.RECOVERING,
    (Phase.RECOVERING, Event.RECOVERED): Phase.FLYING,
    (Phase.ASKED, Event.RECOVERED): Phase.FLYING,
    (Phase.HOLDING, Event.RESUME): Phase.RECOVERING,
}


def _flight(phase: Phase, event: Event) -> Phase:
    if event is Event.FINISH:
        return Phase.GROUND
    if event is Event.HOLD and phase in UNDER_AGENT:
        return Phase.HOLDING
    return _ARROWS.get((phase, event), phase)


def transition(phase: Phase, beneath: Phase, event: Event) -> tuple[Phase, Phase]:
    """The vehicle's (phase, beneath) after `event`. `beneath` is the flight phase under a lost
    link, and the phase itself otherwise."""
    if phase is Phase.DEGRADED or event is Event.DEGRADE:
        return Phase.DEGRADED, Phase.DEGRADED
    if phase is Phase.LOST:
        if event is Event.LINK_BACK:
            back = Phase.RECOVERING if beneath in UNDER_AGENT else beneath
            return back, back
        return Phase.LOST, _flight(beneath, event)
    if event is Event.LINK_LOST:
        return Phase.LOST, phase
    after = _flight(phase, event)
    return after, after


def status_of(phase: Phase) -> str:
    """What the agent tells its peers: "degraded", "lost" or "ok"."""
    if phase is Phase.DEGRADED:
        return "degraded"
    return "lost" if phase is Phase.LOST else "ok"
