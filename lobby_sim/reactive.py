"""The reactive (wake-word) control policy of the paper's user study.

The robot never initiates: it answers a visitor who has come up to it and addressed it (in the
paper, by saying the wake word; here a visitor standing in front of the robot, waving/speaking
to it). It then greets and offers its service.
"""

from __future__ import annotations

import numpy as np

from lobby_sim.actions import ActionLibrary
from lobby_sim.snapshot import CLASS_PERSON, WorldSnapshot

WAKE_DISTANCE = 2.0
"""A visitor must be this close to be heard [m]."""


class ReactivePolicy:
    """Answers only people who address the robot.

    Args:
        library: the action library.
        rng: generator for the choice among the fitting welcome actions.
        max_tokens: M, the number of target bits.
    """

    def __init__(self, library: ActionLibrary, rng: np.random.Generator, max_tokens: int):
        self.library = library
        self.rng = rng
        self.max_tokens = max_tokens
        self.answered: set[int] = set()
        self._welcome = library.ids_for("welcome_service", "none")

    @staticmethod
    def episode_rng(episode_seed: int) -> np.random.Generator:
        """The policy's own stream for one seeded episode (stream 4 of that seed)."""
        return np.random.default_rng([episode_seed, 4])

    @classmethod
    def for_episode(cls, library: ActionLibrary, episode_seed: int, max_tokens: int
                    ) -> ReactivePolicy:
        """The policy of one seeded episode: its choices depend on that seed only.

        The online study and PPO's online validation so score it alike on the same episodes.
        """
        return cls(library, cls.episode_rng(episode_seed), max_tokens)

    def reset(self) -> None:
        """Forget who was answered (a new episode)."""
        self.answered.clear()

    def act(self, snap: WorldSnapshot, person_ids: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """(1 + M,) int64 action: answer the nearest visitor who addresses the robot."""
        out = np.zeros(1 + self.max_tokens, dtype=np.int64)
        if snap.robot_busy or snap.num_pedestrians == 0:
            return out
        calling = (snap.phase == "wait_service") & snap.waving & (
            snap.distances_to_robot() < WAKE_DISTANCE)
        slots = (classes == CLASS_PERSON) & (person_ids >= 0)
        for row in np.flatnonzero(calling):
            pid = int(snap.ped_ids[row])
            if pid in self.answered or pid not in person_ids[slots]:
                continue
            self.answered.add(pid)
            out[0] = int(self.rng.choice(self._welcome))
            out[1:] = slots & (person_ids == pid)
            return out
        return out
