"""The scripted expert: when, whom and how to greet, from privileged state and social rules.

It plays the paper's human annotators. It may read true intentions, positions and attributes,
but never the hidden traits the response model uses (hurry, sociability): it judges a hurried
passer by speed, as a person would. Rules:

- Hall's proxemics: greet in the social zone (1.2-3.6 m); visitors who come up to be served are
  greeted as they arrive in front of the robot.
- Kendon's greeting phases: a greeting starts with sighting and orientation, so the expert waits
  until the person (or one member of a group) turns toward the robot.
- The category follows the intention and context, the salutation the visible attributes; the
  action is weighted-sampled among the fitting ones; each person cools down after a greeting
  that reached them (an executed action, whoever chose it), never after a mere label.

Output is the env's action format: ``[action_id, target bit per token slot]``.
"""

from __future__ import annotations

import numpy as np

from lobby_sim.actions import ActionLibrary
from lobby_sim.snapshot import CLASS_PERSON, CLASS_SUITCASE, WorldSnapshot

SOCIAL_ZONE = (1.2, 3.6)
"""Hall's social zone [m]: where a proactive greeting is appropriate."""

SERVICE_ZONE = (0.6, 2.4)
"""Distance at which a visitor walking up to the robot is welcomed [m]."""

FACING_COS = 0.5
"""Cosine of the head-to-robot angle above which a person counts as oriented to the robot."""

HURRIED_SPEED = 1.55
"""Walkers faster than this look hurried to the expert, who then stays quiet [m/s]."""

COOLDOWN = 30.0
"""The expert does not address a person again within this time [s]."""

PASSER_GREET_DISTANCE = 3.0
"""Unhurried passers who look at the robot within this distance get a casual greeting [m]."""

NEAREST_OPPORTUNITY = min(SOCIAL_ZONE[0], SERVICE_ZONE[0])
FARTHEST_OPPORTUNITY = max(SOCIAL_ZONE[1], SERVICE_ZONE[1], PASSER_GREET_DISTANCE)
"""Every greeting needs its person between these distances [m]: the zones above (a passer's
between the social zone's near edge and ``PASSER_GREET_DISTANCE``)."""

MOTION_PREFERENCE = {
    "greet": ("wave", "nod", "bow", "raise_hand"),
    "greet_group": ("wave", "raise_hand", "bow"),
    "greet_child": ("give_me_five", "wave", "hug"),
    "offer_help": ("point", "nod", "raise_hand"),
    "photo_pose": ("superman", "altman", "twist_head"),
    "invite_game": ("give_me_five", "twist_head", "clap"),
    "welcome_service": ("bow", "shake_hand", "nod"),
    "luggage_help": ("point", "nod"),
    "farewell": ("wave", "bow"),
}
"""Motions an annotator picks three times as often for each category."""


def action_preference(library: ActionLibrary) -> np.ndarray:
    """(K+1,) the expert's sampling weight of each action within its (category, salutation)."""
    pref = np.ones(len(library))
    for k, a in enumerate(library.actions):
        if a.motion in MOTION_PREFERENCE.get(a.category, ()):
            pref[k] = 3.0
    return pref


def equivalent_action_distribution(library: ActionLibrary) -> np.ndarray:
    """(K+1, K+1) float32: row a is the expert's choice distribution given that it chose a.

    The expert decides a category and a salutation from what it sees, then samples the action
    among that pair's actions by :func:`action_preference`; so an action label ``a`` says "one
    of ``a``'s (category, salutation) actions, drawn with these weights". Row 0 (NULL) is
    one-hot. Behaviour cloning can train on the row instead of the one label: the same
    cross-entropy in expectation over the expert's draw, without its variance.
    """
    pref = action_preference(library)
    n = len(library)
    out = np.zeros((n, n), np.float32)
    out[0, 0] = 1.0
    # One key per (category, salutation) pair.
    pair = library.category_ids * 1000 + library.salutation_ids
    for key in np.unique(pair[1:]):
        ids = np.flatnonzero(pair == key)
        ids = ids[ids > 0]
        out[np.ix_(ids, ids)] = (pref[ids] / pref[ids].sum())[None, :]
    return out


class ScriptedExpert:
    """Labels when, whom and how to greet.

    Args:
        library: the action library.
        rng: generator for the expert's own choices (which fitting action, which salutation).
        max_tokens: M, the number of token slots of the action's target bits.
    """

    def __init__(self, library: ActionLibrary, rng: np.random.Generator, max_tokens: int):
        self.library = library
        self.rng = rng
        self.max_tokens = max_tokens
        self.last_addressed: dict[int, float] = {}
        self._seen_greetings: dict[int, int] = {}
        self._weights = action_preference(library)

    def reset(self) -> None:
        """Forget everyone (a new episode)."""
        self.last_addressed.clear()
        self._seen_greetings.clear()

    def _note_robot(self, snap: WorldSnapshot) -> None:
        # The only source of the cool-down. Whoever acts (the expert, a learner, a random
        # policy), a person cools down once a robot action has reached them: the world raises
        # greeted_count when it applies their response. Labelling alone never counts, so
        # info["expert_action"] stays the expert's label whoever acts (issue #14).
        for pid, count in zip(snap.ped_ids.tolist(), snap.greeted_count.tolist()):
            if count > self._seen_greetings.get(pid, 0):
                self._seen_greetings[pid] = count
                self.last_addressed[pid] = snap.time

    def _cooling(self, pid: int, now: float) -> bool:
        t = self.last_addressed.get(pid)
        return t is not None and now - t < COOLDOWN

    def decide(self, snap: WorldSnapshot, visible_ids: set[int]) -> tuple[int, list[int]]:
        """The expert's decision: (action id, addressed person ids); (0, []) = do nothing.

        Deciding does not mark anyone as addressed: a person cools down (``COOLDOWN`` s) only
        after an executed action reached them, which the expert reads from
        ``snap.greeted_count``. So while nobody executes the labels, the same opportunity is
        labelled at every step the robot is idle.

        Args:
            snap: the world state.
            visible_ids: ids of the persons the camera shows now (one can only address them).
        """
        self._note_robot(snap)
        if snap.robot_busy or snap.num_pedestrians == 0:
            return 0, []
        now = snap.time
        dist = snap.distances_to_robot()
        if not ((dist >= NEAREST_OPPORTUNITY) & (dist <= FARTHEST_OPPORTUNITY)).any():
            return 0, []  # the common case: nobody at a distance any greeting needs
        facing = snap.facing_robot() > FACING_COS
        speed = np.linalg.norm(snap.velocities, axis=1)
        best: tuple[float, int, list[int], str] | None = None
        for row, pid in enumerate(snap.ped_ids.tolist()):
            if pid not in visible_ids or self._cooling(pid, now) or snap.engaged[row]:
                continue
            intention = str(snap.intentions[row])
            d = float(dist[row])
            if intention == "group":
                g = int(snap.group_ids[row])
                rows = np.flatnonzero(snap.group_ids == g)
                members = [int(snap.ped_ids[r]) for r in rows]
                if not (SOCIAL_ZONE[0] <= d <= SOCIAL_ZONE[1]) or not facing[rows].any():
                    continue
                if any(self._cooling(m, now) for m in members):
                    continue
                if not all(m in visible_ids for m in members):
                    continue  # wait until the camera shows the whole party: greet them all
                targets = members
                category = "greet_group"
            elif intention == "approaching":
                if not (SERVICE_ZONE[0] <= d <= SERVICE_ZONE[1]) or not facing[row]:
                    continue
                targets, category = [pid], "welcome_service"
            elif intention in ("photo", "lost"):
                if not (SOCIAL_ZONE[0] <= d <= SOCIAL_ZONE[1]) or not facing[row]:
                    continue
                if intention == "photo":
                    if snap.phase[row] not in ("prepare", "pose"):
                        continue  # let them get into position first
                    category = "photo_pose"
                else:
                    owner = snap.obj_owner == pid
                    has_suitcase = bool((snap.obj_class[owner] == CLASS_SUITCASE).any())
                    category = "luggage_help" if has_suitcase else "offer_help"
                if snap.age_groups[row] == "child" and intention == "lost":
                    category = "greet_child"
                targets = [pid]
            elif intention == "passing":
                # A casual greeting for an unhurried passer who looks at the robot nearby.
                if speed[row] > HURRIED_SPEED or d > PASSER_GREET_DISTANCE or d < SOCIAL_ZONE[0]:
                    continue
                if not facing[row]:
                    continue
                targets, category = [pid], "greet"
            else:
                continue  # waiting visitors are left in peace
            # The closest opportunity first.
            if best is None or d < best[0]:
                best = (d, row, targets, category)
        if best is None:
            return 0, []
        _, row, targets, category = best
        salutation = self._salutation(snap, row, category, len(targets))
        ids = self.library.ids_for(category, salutation)
        if ids.size == 0:
            ids = self.library.ids_for(category)
        w = self._weights[ids]
        action = int(ids[int(self.rng.choice(ids.size, p=w / w.sum()))])
        # No cool-down here: a label is only a label. If nobody executes it (a learner, a
        # random or a NULL policy acts), the person still deserves the greeting at the next
        # step; the cool-down starts when an action reaches them (_note_robot, issue #14).
        return action, targets

    def _salutation(self, snap: WorldSnapshot, row: int, category: str, n_targets: int) -> str:
        if category == "greet_group":
            return "everyone" if self.rng.random() < 0.7 else "none"
        if snap.age_groups[row] == "child":
            return "little_friend" if category in ("greet_child", "photo_pose",
                                                   "invite_game") else "none"
        if self.rng.random() < 0.35:
            return "none"
        return "miss" if snap.genders[row] == "female" else "sir"

    def act(self, snap: WorldSnapshot, person_ids: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """The expert's action in the env's format: (1 + M,) int64.

        Args:
            snap: the world state.
            person_ids: (M,) person id shown by each token slot of the latest frame (-1 none).
            classes: (M,) class of each slot (targets are person tokens only).
        """
        out = np.zeros(1 + self.max_tokens, dtype=np.int64)
        person_slots = (classes == CLASS_PERSON) & (person_ids >= 0)
        visible = set(person_ids[person_slots].tolist())
        action, targets = self.decide(snap, visible)
        if action:
            out[0] = action
            out[1:] = person_slots & np.isin(person_ids, targets)
        return out

