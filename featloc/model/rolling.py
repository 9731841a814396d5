"""Convex corners crossed by a round tip: a roll as a chamfer, or a flight (beyond the paper).

The paper's modes are straight segments: at every corner the tip's path has a kink and the velocity an
impulse.  That is exact for a point tip, and at a concave corner for a round one too (the sphere goes from
touching one face to touching both at one instant).  Over a *convex* edge a sphere of radius ``r`` rolls: its
centre turns on an arc of radius ``r`` about the edge through the turn ``theta``, and the velocity does not jump.
Fitting one kink to that arc puts the corner's time early (seen in MuJoCo: -3.2 ms at r = 8 mm on the finger's
ledge, growing with r).

An arc cannot be a mode here: a mode is a direction, not a place, and a tip constrained only to turn at the
curvature 1/r has no edge holding it (its linearization has a growing mode, seen at +320 1/s on the finger,
which the real edge does not have).  So the arc is replaced by its tangent at the middle: a *chamfer* mode at
the mean angle of the two faces between them.  The centre path then has two kinks of theta/2 instead of one of
theta, its largest distance from the arc falls from ``r (1/cos(theta/2) - 1)`` to ``r (1/cos(theta/4) - 1)``,
and it touches the arc where the corner's bisector crosses it.  A chamfered corner has two impulse times, a
quarter of the roll (``r theta / (4 |u|)``) either side of its middle.  The corner is where the two faces' lines
through the contact points at both kinks meet (:func:`featloc.model.surface.contact_point`), its time when the
centre crosses the corner's bisector.  Whether a corner is convex follows from the faces and the direction of
travel.

A heavier arm flies off a convex edge instead (seen in MuJoCo: the Omni's tip up to 0.9 mm off for 38-76 ms,
and a kink came out ~10 ms late, near the landing).  The *flight* mode is the arm without contact
(:class:`featloc.model.dynamics.FlightDynamics`) from a lift-off to a plastic landing on the next face; the same two
impulse times and the same feature rule apply.  ``localize(convex="auto")`` keeps the kink fit or a choice
of chamfer or flight per convex corner, whichever converged fit has the least BIC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from featloc.model.scenario import Mode

KINDS = ("chamfer", "flight")


def is_roll(name: str) -> bool:
    """Whether a mode name is a convex-corner mode inserted by :func:`with_rolls`."""
    return name.startswith(tuple(f"{k}:" for k in KINDS))


def is_convex(before: Mode, after: Mode, direction: float) -> bool:
    """Whether the corner from ``before`` to ``after`` is convex for a tip moving along ``direction`` (the sign
    of its velocity along ``before``'s tangent): the path turns away from ``before``'s outward normal."""
    d_after = math.copysign(1.0, direction) * after.tangent
    return bool(d_after @ before.normal < -1e-9)


def roll_mode(before: Mode, after: Mode, kind: str = "chamfer") -> Mode:
    """The mode between ``before`` and ``after`` over a convex corner: the ``"chamfer"`` at their mean direction
    with the larger friction, or the ``"flight"`` off the surface (no contact) from ``before``."""
    name = f"{kind}:{before.name}->{after.name}"
    if kind == "flight":
        return Mode(name, before.angle_deg, before.friction, contact=False)
    if kind != "chamfer":
        raise ValueError(f"convex-corner model must be one of {KINDS}, got {kind!r}")
    mean = before.tangent + after.tangent
    return Mode(name, math.degrees(math.atan2(mean[2], mean[0])), max(before.friction, after.friction))


def turn_angle(before: Mode, after: Mode) -> float:
    """The angle (rad, in [0, pi]) the direction of travel turns through at the corner."""
    return math.acos(float(np.clip(before.tangent @ after.tangent, -1.0, 1.0)))


@dataclass(frozen=True)
class RolledSequence:
    """A sequence with a chamfer inserted at each convex corner: the scenario with the chamfer modes added, the
    new sequence, and for each switch of the new one the corner (index in the original sequence) it belongs to."""

    scenario: object
    sequence: tuple[str, ...]
    corner_of_switch: tuple[int, ...]
    rolled: tuple[bool, ...]  # per original corner
    original: tuple[str, ...] = ()  # the sequence before the insertions

    def turn(self, k: int) -> float:
        """The turn (rad) of the direction of travel at original corner ``k``."""
        modes = self.scenario.modes
        return turn_angle(modes[self.original[k]], modes[self.original[k + 1]])


def with_rolls(scenario, sequence, directions, kind="chamfer", radius: float | None = None) -> RolledSequence:
    """Insert a ``kind`` mode (:func:`roll_mode`; one kind, or one per corner) at each convex corner of
    ``sequence``.  ``directions[k]`` is the sign of the tip's velocity along the tangent of the segment before
    corner ``k``.  A chamfer needs a round tip: with ``radius`` (default ``[robot] tip_radius``) 0 there are
    none; a flight needs none."""
    sequence = tuple(sequence)
    radius = float(scenario.robot.tip_radius if radius is None else radius)
    if len(directions) != len(sequence) - 1:
        raise ValueError(f"need one direction per corner ({len(sequence) - 1}), got {len(directions)}")
    kinds = [kind] * len(directions) if isinstance(kind, str) else list(kind)
    modes = dict(scenario.modes)
    seq, owner, rolled = [sequence[0]], [], []
    for k, (a, b) in enumerate(zip(sequence[:-1], sequence[1:], strict=True)):
        convex = (radius > 0 or kinds[k] == "flight") and is_convex(modes[a], modes[b], directions[k])
        rolled.append(convex)
        if convex:
            roll = roll_mode(scenario.modes[a], scenario.modes[b], kinds[k])
            modes.setdefault(roll.name, roll)
            seq.append(roll.name)
            owner.append(k)
        seq.append(b)
        owner.append(k)
    return RolledSequence(scenario.replace(modes=modes) if any(rolled) else scenario, tuple(seq), tuple(owner),
                          tuple(rolled), sequence)


def split_times(rolled: RolledSequence, tau, half_durations) -> np.ndarray:
    """Impulse times of the chamfered sequence from one time per corner: a chamfered corner at ``tau_k`` has
    its kinks ``half_durations[k]`` before and after it."""
    tau = np.asarray(tau, float)
    out = []
    for k, convex in enumerate(rolled.rolled):
        if convex:
            out += [tau[k] - half_durations[k], tau[k] + half_durations[k]]
        else:
            out.append(tau[k])
    return np.array(out)
