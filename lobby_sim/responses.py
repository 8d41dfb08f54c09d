"""How a pedestrian responds to a robot action, and the reward terms of those responses.

The response model is separate from the expert on purpose, with its own probabilities and the
hidden traits (hurry, sociability) that the expert never reads: the expert is good, not perfect,
so a learner that watches how people respond can do better.

For each addressed person the outcome is one of ``engage`` (stops and interacts),
``acknowledge`` (looks, smiles, walks on), ``ignore`` or ``annoyed`` (speeds up, veers away).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lobby_sim.actions import ActionLibrary
from lobby_sim.config import RECEPTIVE_INTENTIONS, RewardConfig
from lobby_sim.snapshot import CLASS_SUITCASE, WorldSnapshot

RESPONSES: tuple[str, ...] = ("engage", "acknowledge", "ignore", "annoyed")
"""The possible responses, in a fixed order."""

# Hall's proxemic zones [m] (Hall 1966): intimate < 0.45 < personal < 1.2 < social < 3.6.
INTIMATE = 0.45
PERSONAL = 1.2
SOCIAL = 3.6

CATEGORY_FIT: dict[str, dict[str, float]] = {
    # How well each action category fits each intention, in [0, 1].
    "passing": {"greet": 0.35, "farewell": 0.15, "luggage_help": 0.1, "welcome_service": 0.1},
    "photo": {"photo_pose": 1.0, "invite_game": 0.45, "greet": 0.4, "greet_child": 0.3},
    "lost": {"offer_help": 1.0, "welcome_service": 0.55, "luggage_help": 0.5, "greet": 0.35},
    "group": {"greet_group": 1.0, "invite_game": 0.35, "greet": 0.3, "photo_pose": 0.2},
    "approaching": {"welcome_service": 1.0, "greet": 0.8, "offer_help": 0.75, "greet_child": 0.4},
    "waiting": {"invite_game": 0.3, "greet": 0.25, "welcome_service": 0.2},
}
"""Fit of an action category to a person's intention (missing pairs fit 0.05)."""

ZONE_FACTOR = {"intimate": 0.35, "personal": 0.85, "social": 1.0, "public": 0.3}
"""Engagement multiplier of each proxemic zone (greeting from afar rarely works)."""


def proxemic_zone(distance: float) -> str:
    """Hall's zone of a distance [m]: intimate, personal, social or public."""
    if distance < INTIMATE:
        return "intimate"
    if distance < PERSONAL:
        return "personal"
    if distance < SOCIAL:
        return "social"
    return "public"


def salutation_fit(salutation: str, gender: str, age_group: str, group_size: int) -> float:
    """How wrong a salutation is for a person: 0 = fine, up to 1 = offensive.

    Calling a woman "sir" (or a man "miss") goes badly; "little friend" suits only children;
    "everyone" addressed to one person is odd but harmless.
    """
    if salutation == "none":
        return 0.0
    if salutation == "little_friend":
        return 0.0 if age_group == "child" else 0.7
    if salutation == "everyone":
        return 0.0 if group_size > 1 else 0.2
    if age_group == "child":
        return 0.3
    wrong = (salutation == "sir" and gender == "female") or (
        salutation == "miss" and gender == "male")
    return 0.9 if wrong else 0.0


@dataclass(frozen=True)
class Response:
    """The response of one addressed person.

    Attributes:
        ped_id: who responded.
        kind: one of :data:`RESPONSES`.
        probabilities: (4,) the probabilities it was drawn from (in :data:`RESPONSES` order).
    """

    ped_id: int
    kind: str
    probabilities: tuple[float, float, float, float]


class ResponseModel:
    """Draws each addressed person's response to an action.

    Args:
        library: the action library (for the category and salutation of an action).
    """

    def __init__(self, library: ActionLibrary):
        self.library = library

    def probabilities(self, snap: WorldSnapshot, row: int, action_id: int,
                      group_size: int) -> np.ndarray:
        """(4,) probabilities of engage / acknowledge / ignore / annoyed for person ``row``."""
        act = self.library.actions[action_id]
        intention = str(snap.intentions[row])
        fit = CATEGORY_FIT.get(intention, {}).get(act.category, 0.05)
        owner = snap.obj_owner == snap.ped_ids[row]
        if act.category == "luggage_help" and (snap.obj_class[owner] == CLASS_SUITCASE).any():
            fit = max(fit, 0.85)
        if act.category == "greet_child" and snap.age_groups[row] == "child":
            fit = max(fit, 0.9)
        if act.category == "farewell" and snap.greeted_count[row] > 0:
            fit = max(fit, 0.6)  # a goodbye after an interaction is welcome
        distance = float(np.linalg.norm(snap.positions[row] - snap.robot_position))
        zone = proxemic_zone(distance)
        if intention == "approaching" and zone == "personal":
            zone = "social"  # they came up to be served: close is right
        facing = float(snap.facing_robot()[row]) > 0.5
        wrong_salutation = salutation_fit(act.salutation, str(snap.genders[row]),
                                          str(snap.age_groups[row]), group_size)
        repeats = int(snap.greeted_count[row])
        hurried = bool(snap.hurried[row])
        sociable = float(snap.sociability[row])

        engage = fit * ZONE_FACTOR[zone] * (1.0 if facing else 0.5) * (0.7 + 0.6 * sociable)
        engage *= (1.0 - wrong_salutation) * (0.35 ** repeats) * (0.15 if hurried else 1.0)
        if snap.engaged[row]:
            engage *= 0.3  # already interacting
        engage = min(engage, 0.97)
        annoyed = 0.02 + 0.12 * (1.0 - fit) + 0.6 * wrong_salutation + 0.22 * repeats
        annoyed += (0.35 if hurried else 0.0) + (0.3 if zone == "intimate" else 0.0)
        annoyed *= 1.2 - 0.6 * sociable
        annoyed = min(annoyed, 0.95) * (1.0 - engage)
        rest = max(0.0, 1.0 - engage - annoyed)
        acknowledge = rest * (0.3 + 0.5 * sociable)
        ignore = rest - acknowledge
        p = np.array((engage, acknowledge, ignore, annoyed))
        return p / p.sum()

    def respond(self, snap: WorldSnapshot, action_id: int, target_ids: list[int],
                rng: np.random.Generator,
                rng_of: Callable[[int], np.random.Generator | None] | None = None
                ) -> list[Response]:
        """Draw a response for every addressed person present in ``snap``.

        Each is drawn from ``rng_of(ped_id)`` where that gives a generator (the person's own
        stream, ``episode.random_streams = "per_person"``), else from ``rng``.
        """
        if action_id == 0:
            return []
        present = [t for t in target_ids if snap.index_of(t) >= 0]
        out = []
        for pid in present:
            row = snap.index_of(pid)
            g = int(snap.group_ids[row])
            group_size = int((snap.group_ids == g).sum()) if g >= 0 else 1
            p = self.probabilities(snap, row, action_id, max(group_size, len(present)))
            own = rng_of(pid) if rng_of is not None else None
            kind = RESPONSES[int((rng if own is None else own).choice(4, p=p))]
            out.append(Response(pid, kind, tuple(float(x) for x in p)))
        return out


def reward_terms(cfg: RewardConfig, responses: list[Response], action_started: bool,
                 had_target: bool, missed: int) -> dict[str, float]:
    """The reward terms of one env step (their sum is the reward).

    Args:
        cfg: weights.
        responses: responses drawn this step.
        action_started: whether a (non-NULL) action was started this step.
        had_target: whether that action addressed at least one person present.
        missed: receptive visitors who left this step without ever engaging.
    """
    counts = {k: 0 for k in RESPONSES}
    for r in responses:
        counts[r.kind] += 1
    return {
        "engage": cfg.engage * counts["engage"],
        "acknowledge": cfg.acknowledge * counts["acknowledge"],
        "ignore": cfg.ignore * counts["ignore"],
        "annoyed": cfg.annoyed * counts["annoyed"],
        "missed": cfg.missed * missed,
        "action_cost": cfg.action_cost if action_started else 0.0,
        "no_target": cfg.no_target if action_started and not had_target else 0.0,
    }


def is_receptive(intention: str) -> bool:
    """Whether a visitor with this intention wants the robot (the success-rate base)."""
    return intention in RECEPTIVE_INTENTIONS
