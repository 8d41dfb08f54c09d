"""Synthetic visual-token sensor: the paper's YOLOv4 + RoIAlign tokens (eq. 1), synthesised.

:class:`VisualTokenSensor` turns a :class:`~lobby_sim.snapshot.WorldSnapshot` into a
:class:`TokenFrame` of at most M tokens: a box, a class and a D-dimensional appearance feature per
detection, plus ground truth (which person, which owner, false positive, distance) that belongs in
``info``, never in the observation.

The detector (:class:`~lobby_sim.camera.Camera` does the geometry):

* misses: detection probability falls with small boxes, occlusion and bad light (backlit scenes
  lower the contrast of people), from a base ``SensorConfig.miss_rate``;
* box jitter: Gaussian corner noise of ``box_jitter`` x the box size, more in bad light;
* class confusions between look-alikes (backpack / handbag / suitcase; tie / cell phone);
* false positives: Poisson(``false_positives_per_frame``) clutter boxes, mostly non-person.

The appearance feature is a frozen random non-linear map, the "backbone" (seeded by
``SensorConfig.backbone_seed``), of a 40-d latent:

=========  =====  ==================================================================
slots      size   content
=========  =====  ==================================================================
0-15       16     identity (``WorldSnapshot.appearance``; for objects partly the owner's)
16-20      5      attributes: female, child, senior, height, wears a tie
21-29      9      pose relative to the camera: cos / sin of body yaw and head yaw minus the
                  bearing from the person to the camera (1, 0 = facing the robot), phone raised,
                  waving, walking speed, talking, sitting
30-39      10     class code (each class its own prototype; objects get a whole prototype latent)
=========  =====  ==================================================================

``latent -> tanh(W1 z + b1) (128) -> W2 (D) -> L2-normalise x sqrt(D)``, so the elements have unit
scale and no latent slot appears as a feature dimension. Noise enters at all three stages (latent,
hidden, output) and grows with distance, occlusion and bad light; the hidden-stage noise lies in
the same subspace as the signal, so it cannot be projected away. In bad light, and far more when
backlit, the latent loses contrast (it is scaled towards zero): the face-related slots (head pose,
talking, tie) as ``contrast_face``, the body-related ones (identity, silhouette, arms, phone held
up) as ``sqrt(contrast_face)``. Feature noise is zero-mean uniform with the stated std.

Randomness: the backbone comes from its own ``np.random.default_rng(backbone_seed)`` at
construction; every per-frame draw comes from the generator passed to
:meth:`VisualTokenSensor.observe`, in a fixed order, so equal generator states give equal frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lobby_sim.camera import Camera, CameraView
from lobby_sim.config import ScenarioConfig
from lobby_sim.snapshot import (
    APPEARANCE_DIM,
    CLASS_BACKPACK,
    CLASS_HANDBAG,
    CLASS_PERSON,
    CLASS_PHONE,
    CLASS_SUITCASE,
    CLASS_TIE,
    WorldSnapshot,
)

NUM_CLASSES = 7
"""Class ids 0..6 (0 = padding)."""

# Latent layout (see the module docstring).
ID = slice(0, APPEARANCE_DIM)
A_FEMALE, A_CHILD, A_SENIOR, A_HEIGHT, A_TIE = range(16, 21)
P_BODY_COS, P_BODY_SIN, P_HEAD_COS, P_HEAD_SIN = range(21, 25)
P_PHONE, P_WAVING, P_WALKING, P_TALKING, P_SITTING = range(25, 30)
CODE = slice(30, 40)
LATENT_DIM = 40
HIDDEN_DIM = 128

IDENTITY_GAIN = 1.3
"""Latent scale of the identity slots: who someone is dominates how their features look."""

POSE_GAIN = 1.5
"""Latent scale of the pose slots: pose states stay salient next to identity."""

OWNER_SHARE = 0.5
"""Share of the owner's identity in a carried object's latent (a bag matches its owner's look)."""

CONFUSION_GROUPS: dict[int, tuple[int, ...]] = {
    CLASS_BACKPACK: (CLASS_HANDBAG, CLASS_SUITCASE),
    CLASS_HANDBAG: (CLASS_BACKPACK, CLASS_SUITCASE),
    CLASS_SUITCASE: (CLASS_BACKPACK, CLASS_HANDBAG),
    CLASS_TIE: (CLASS_PHONE, CLASS_PHONE),
    CLASS_PHONE: (CLASS_TIE, CLASS_TIE),
}
"""Look-alike classes a detection may be labelled as (two choices each, picked uniformly)."""

MIN_VISIBILITY = 0.05
"""Below this visible share nothing can be detected (and an owner's objects are not either)."""

FP_PERSON_SHARE = 0.25
"""Share of false positives labelled person."""


@dataclass(frozen=True)
class PersonFields:
    """The per-person fields the appearance latent reads, (P,) or (P, k) each.

    They mean what the :class:`WorldSnapshot` fields of the same names mean; a snapshot has them
    all, so either one goes to :meth:`VisualTokenSensor.person_latents`. The batched sensor
    concatenates its lobbies' into one of these.
    """

    appearance: np.ndarray
    genders: np.ndarray
    age_groups: np.ndarray
    heights: np.ndarray
    body_yaw: np.ndarray
    head_yaw: np.ndarray
    phone_raised: np.ndarray
    waving: np.ndarray
    velocities: np.ndarray
    talking: np.ndarray
    sitting: np.ndarray


@dataclass(frozen=True)
class TokenFrame:
    """One frame of visual tokens (M slots) with its ground truth.

    Attributes:
        features: (M, D) float32 appearance features, zeros in padding slots.
        boxes: (M, 4) float32 normalised (x1, y1, x2, y2), zeros in padding slots.
        classes: (M,) int64 class ids, 0 = padding.
        mask: (M,) int8, 1 = valid token.
        person_ids: (M,) int64 ground truth: the person a person token shows, -1 otherwise.
        owner_ids: (M,) int64 ground truth: for objects the carrier's id, for persons their own
            id, -1 for padding and false positives.
        false_positive: (M,) bool ground truth.
        distances: (M,) float32 ground truth ground-plane distance to the camera [m]; 0 in
            padding and for false positives.
    """

    features: np.ndarray
    boxes: np.ndarray
    classes: np.ndarray
    mask: np.ndarray
    person_ids: np.ndarray
    owner_ids: np.ndarray
    false_positive: np.ndarray
    distances: np.ndarray

    @property
    def num_valid(self) -> int:
        """Number of valid (non-padding) tokens."""
        return int(self.mask.sum())

    @staticmethod
    def empty(max_tokens: int, feature_dim: int) -> TokenFrame:
        """An all-padding frame of ``max_tokens`` slots (frames before the episode start)."""
        m = max_tokens
        return TokenFrame(
            features=np.zeros((m, feature_dim), np.float32), boxes=np.zeros((m, 4), np.float32),
            classes=np.zeros(m, np.int64), mask=np.zeros(m, np.int8),
            person_ids=np.full(m, -1, np.int64), owner_ids=np.full(m, -1, np.int64),
            false_positive=np.zeros(m, bool), distances=np.zeros(m, np.float32),
        )


class VisualTokenSensor:
    """The robot's token extractor for one scenario.

    Everything that depends only on the config (camera, backbone weights, class prototypes, light
    constants) is built here; :meth:`observe` only does per-frame work.

    Args:
        cfg: the scenario; uses ``sensor``, ``robot`` and ``lobby.obstacles``.
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        s = cfg.sensor
        self.cfg = cfg
        self.camera = Camera(cfg)
        self.max_tokens = int(s.max_tokens)
        self.feature_dim = int(s.feature_dim)
        self.feature_scale = math.sqrt(self.feature_dim)
        self.noise_dim = LATENT_DIM + HIDDEN_DIM + self.feature_dim
        """Uniforms drawn per kept token for its feature noise (latent, hidden, output)."""

        # The frozen backbone: its own generator, so the map depends on backbone_seed alone.
        g = np.random.default_rng(s.backbone_seed)
        self._w1 = (g.standard_normal((LATENT_DIM, HIDDEN_DIM)) * (1.6 / math.sqrt(LATENT_DIM))
                    ).astype(np.float32)
        self._b1 = (0.3 * g.standard_normal(HIDDEN_DIM)).astype(np.float32)
        self._w2 = (g.standard_normal((HIDDEN_DIM, self.feature_dim)) / math.sqrt(HIDDEN_DIM)
                    ).astype(np.float32)
        codes = g.standard_normal((NUM_CLASSES, CODE.stop - CODE.start))
        # Object prototypes: a whole latent per class (what a bag looks like), with its code.
        self._prototypes = (0.7 * g.standard_normal((NUM_CLASSES, LATENT_DIM))).astype(np.float32)
        self._prototypes[:, CODE] = codes
        self._person_code = codes[CLASS_PERSON].astype(np.float32)

        # Light: contrast of faces falls with darkness and much more against bright windows;
        # bodies (silhouettes) keep more of it.
        light = float(np.clip(s.light, 0.05, 1.0))
        self.contrast_face = math.sqrt(light) * (0.75 if s.backlit else 1.0)
        self.contrast_body = math.sqrt(self.contrast_face)
        bad = 1.0 - self.contrast_body
        self._miss = float(np.clip(s.miss_rate, 0.0, 1.0))
        # Smallest reliably detected box, as sqrt(w * h) in pixels (about 14 px at 720p, bright).
        self._size50 = 14.0 * (s.image_height / 720.0) / self.contrast_body
        self._size_soft = 0.3 * self._size50
        self._vis50 = 0.25 + 0.3 * bad
        self._vis_soft = 0.07
        self._jitter = float(s.box_jitter) * (1.0 + bad)
        self._confusion = float(np.clip(s.class_confusion * (1.0 + bad), 0.0, 1.0))
        # feature_noise already differs per lobby; darkness adds a little on top.
        self._noise = float(s.feature_noise) * (1.0 + 0.5 * bad)
        self._fp_rate = float(max(s.false_positives_per_frame, 0.0))
        confuse = np.zeros((NUM_CLASSES, 2), np.int64)
        for c in range(NUM_CLASSES):
            confuse[c] = CONFUSION_GROUPS.get(c, (c, c))
        self._confuse = confuse
        self._confusable = np.isin(np.arange(NUM_CLASSES), list(CONFUSION_GROUPS))
        # Rows per (rows x 128) @ (128 x D) product: OpenBLAS goes multi-threaded above
        # m * n * k = 4 * 65536, and a threaded product of this size stalls for milliseconds
        # when the other cores are busy (vector envs, training). Small single-threaded blocks
        # cost about the same on an idle machine and never stall.
        self._gemm_rows = max(1, (4 * 65536) // (HIDDEN_DIM * self.feature_dim))
        self._area_px = float(s.image_width * s.image_height)
        self._aspect = s.image_width / s.image_height
        # Per-slot gain and offset of person latents: female -> +-1, height -> (h - 1.7) / 0.3,
        # speed -> share of a typical walking speed; contrast on face / body slots.
        cb, cf, g = self.contrast_body, self.contrast_face, POSE_GAIN
        gain = np.ones(LATENT_DIM)
        off = np.zeros(LATENT_DIM)
        gain[ID] = IDENTITY_GAIN * cb
        gain[A_FEMALE], off[A_FEMALE] = 2.0 * cb, -cb
        gain[A_CHILD] = gain[A_SENIOR] = cb
        gain[A_HEIGHT], off[A_HEIGHT] = 1.0 / 0.3, -1.7 / 0.3
        gain[A_TIE] = cf
        gain[P_BODY_COS] = gain[P_BODY_SIN] = g * cb
        gain[P_HEAD_COS] = gain[P_HEAD_SIN] = g * cf
        gain[P_PHONE] = gain[P_WAVING] = gain[P_SITTING] = g * cb
        gain[P_WALKING] = g * cb / 1.34
        gain[P_TALKING] = g * cf
        self._person_gain = gain.astype(np.float32)
        self._person_offset = off.astype(np.float32)

    # ----------------------------------------------------------------------------------------

    def observe(self, snap: WorldSnapshot, rng: np.random.Generator) -> TokenFrame:
        """Detect, select the top M and featurise what the camera sees in ``snap``.

        Draws from ``rng`` in a fixed order (clutter count, detection uniforms, box jitter,
        feature noise), so the same generator state gives an identical frame.
        :func:`lobby_sim.tokens_batch.observe_many` does the same for many lobbies at once,
        through the same stages (``_detectable`` ... ``_backbone``).

        Args:
            snap: the world state (the camera pose is the robot head's).
            rng: the sensor's own noise stream (never the world's).

        Returns:
            The :class:`TokenFrame`.
        """
        view = self.camera.look(snap)
        p = view.num_persons
        vis = view.visibility
        is_object = np.arange(vis.shape[0]) >= p
        cand = np.flatnonzero(self._detectable(vis, view.owner_rows, is_object))
        n_c = cand.size
        k_fp = int(rng.poisson(self._fp_rate))
        u = rng.random((n_c + k_fp, 5))

        b = view.boxes[cand]
        hit = self._detected(b, vis[cand], u[:n_c, 0])
        det = cand[hit]
        n_d = det.size
        r = n_d + k_fp
        if r == 0:
            return TokenFrame.empty(self.max_tokens, self.feature_dim)

        classes = np.full(r, CLASS_PERSON, np.int64)
        boxes = np.empty((r, 4))
        boxes[:n_d] = b[hit]
        n_p = int(np.count_nonzero(det < p))  # persons come first in the view, so in det too
        if n_p < n_d:
            classes[n_p:n_d] = self._labelled(snap.obj_class[det[n_p:] - p],
                                              u[:n_c][hit][n_p:])
        if k_fp:
            classes[n_d:], boxes[n_d:] = self._clutter(u[n_c:])
        lo, hi = self._jittered(boxes, rng.standard_normal((r, 2, 2)))

        # Top-M: persons first, then larger boxes.
        ext = hi - lo
        order = np.lexsort((-(ext[:, 0] * ext[:, 1]), classes != CLASS_PERSON))
        order = order[: self.max_tokens]
        m = order.size
        true = order < n_d
        rows = det[order[true]]  # view rows of the real detections kept, in slot order
        cls = classes[order]

        person = rows < p
        zt = np.empty((rows.size, LATENT_DIM), np.float32)
        if person.any():
            zt[person] = self._snapshot_latents(snap, view)[rows[person]]
        if not person.all():
            orow = rows[~person]
            zt[~person] = self._object_latents(snap.obj_class[orow - p],
                                               snap.appearance[view.owner_rows[orow]])
        sigma = self._sigma(true, view.distance[rows], view.visibility[rows])
        q = rng.random((m, self.noise_dim), dtype=np.float32)

        out = TokenFrame.empty(self.max_tokens, self.feature_dim)
        out.features[:m] = self._backbone(zt, true, cls, sigma, q, ((0, m),))
        out.boxes[:m, :2] = lo[order]
        out.boxes[:m, 2:] = hi[order]
        out.classes[:m] = cls
        out.mask[:m] = 1
        ids = snap.ped_ids[view.owner_rows[rows]]
        out.owner_ids[:m][true] = ids
        out.person_ids[:m][true] = np.where(person, ids, -1)
        out.false_positive[:m] = ~true
        out.distances[:m][true] = view.distance[rows]
        return out

    # ----------------------------------------------------------------------------------------
    # The stages of observe(), on arrays: one lobby's rows, or many lobbies' concatenated.

    def _detectable(self, vis: np.ndarray, owner_rows: np.ndarray,
                    is_object: np.ndarray) -> np.ndarray:
        """(n,) bool: visible enough to be detected.

        Carried objects are only detectable while their owner is (not fully hidden); the camera
        already gives objects of absent owners (``owner_rows`` -1) zero visibility.
        """
        ok = vis >= MIN_VISIBILITY  # zero wherever not in view
        if is_object.any():
            owners = owner_rows[is_object]
            ok[is_object] &= ok[np.maximum(owners, 0)] & (owners >= 0)
        return ok

    def _detected(self, boxes: np.ndarray, vis: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(n,) bool: which candidates the detector finds, given uniforms ``u`` (n,).

        Misses grow with small boxes (sqrt of the pixel area), low visibility and bad light, on
        top of the base miss rate.
        """
        size = np.sqrt((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) * self._area_px)
        e = np.exp((self._size50 - size) / self._size_soft)
        e += 1.0
        e *= 1.0 + np.exp((self._vis50 - vis) / self._vis_soft)
        return u * e < 1.0 - self._miss

    def _labelled(self, true_class: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(n,) class labels of detected objects: look-alikes confused, given uniforms (n, 5)."""
        swap = self._confusable[true_class] & (u[:, 1] < self._confusion)
        alt = self._confuse[true_class, (u[:, 2] < 0.5).view(np.int8)]
        return np.where(swap, alt, true_class)

    def _clutter(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Classes (k,) and boxes (k, 4) of false positives, given uniforms (k, 5).

        Small-ish clutter boxes inside the image, mostly non-person; "person" clutter is tall
        and thin.
        """
        is_p = u[:, 4] < FP_PERSON_SHARE
        kind = ((u[:, 4] - FP_PERSON_SHARE) * (5 / (1 - FP_PERSON_SHARE))).astype(np.int64)
        classes = np.where(is_p, CLASS_PERSON, CLASS_BACKPACK + np.minimum(kind, 4))
        w = 0.02 + 0.10 * u[:, 2]
        h = np.minimum(w * self._aspect * (0.8 + 1.6 * u[:, 3]) * (1.0 + is_p), 0.6)
        x1 = (1 - w) * u[:, 0]
        y1 = (1 - h) * u[:, 1]
        boxes = np.empty((u.shape[0], 4))
        boxes[:, 0] = x1
        boxes[:, 1] = y1
        boxes[:, 2] = x1 + w
        boxes[:, 3] = y1 + h
        return classes, boxes

    def _jittered(self, boxes: np.ndarray,
                  normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box jitter: corner noise proportional to the box size, re-ordered and clipped.

        Args:
            boxes: (r, 4) boxes, changed in place.
            normal: (r, 2, 2) standard normal draws.

        Returns:
            (lo, hi), each (r, 2): the top-left and bottom-right corners.
        """
        bb = boxes.reshape(-1, 2, 2)
        size_xy = np.maximum(bb[:, 1] - bb[:, 0], 1e-3)
        bb += normal * (self._jitter * size_xy)[:, None, :]
        lo = np.minimum(bb[:, 0], bb[:, 1])
        hi = np.maximum(bb[:, 0], bb[:, 1])
        np.clip(lo, 0.0, 1.0, out=lo)
        np.clip(hi, 0.0, 1.0, out=hi)
        return lo, hi

    def _object_latents(self, true_class: np.ndarray, owner_appearance: np.ndarray
                        ) -> np.ndarray:
        """(n, LATENT_DIM) float32 latents of detected objects.

        The class's prototype (the backbone sees what the object is, not what it was labelled
        as) plus a share of the owner's identity.
        """
        zo = self._prototypes[true_class]
        zo[:, ID] += (OWNER_SHARE * IDENTITY_GAIN * self.contrast_body) * owner_appearance
        return zo

    def _sigma(self, true: np.ndarray, distance: np.ndarray,
               visibility: np.ndarray) -> np.ndarray:
        """(m,) float32 feature-noise std per slot (relative to a unit-norm signal).

        It grows with distance and occlusion; clutter is noised as a half-visible detection
        3 m away.

        Args:
            true: (m,) bool, the slots holding real detections.
            distance: (t,) their distances [m], t = number of true slots, in slot order.
            visibility: (t,) their visible shares.
        """
        sigma = np.full(true.shape[0], self._noise * 1.6 * 1.75, np.float32)
        sigma[true] = self._noise * (1.0 + distance / 5.0) * (2.5 - 1.5 * visibility)
        return sigma

    def _backbone(
        self,
        zt: np.ndarray,
        true: np.ndarray,
        classes: np.ndarray,
        sigma: np.ndarray,
        q: np.ndarray,
        segments: tuple[tuple[int, int], ...],
    ) -> np.ndarray:
        """(m, D) float32 features of the kept slots: noisy latents through the backbone.

        Args:
            zt: (t, LATENT_DIM) latents of the true slots, in slot order.
            true: (m,) bool, the slots holding real detections (the others are clutter).
            classes: (m,) labelled classes of the slots.
            sigma: (m,) noise std per slot (:meth:`_sigma`).
            q: (m, noise_dim) float32 uniforms in [0, 1) for all feature noise, changed in place.
            segments: ``(start, stop)`` row ranges of one lobby each. The products run per
                segment in the same shapes as for a lobby on its own: BLAS picks its kernel by
                the row count, and another kernel rounds differently.
        """
        m = true.size
        # One draw for all feature noise: zero-mean uniform with unit std (cheaper than
        # Gaussian; its shape does not survive the backbone anyway).
        q -= np.float32(0.5)
        q *= np.float32(math.sqrt(12.0))
        ql = q[:, :LATENT_DIM]
        if zt.shape[0] == m:
            z = zt + (0.6 * sigma)[:, None] * ql
        else:
            z = np.empty((m, LATENT_DIM), np.float32)
            z[true] = zt + (0.6 * sigma[true])[:, None] * ql[true]
            # Clutter: a random latent near the labelled class's prototype.
            z[~true] = 0.5 * self._prototypes[classes[~true]] + ql[~true]
        h = np.empty((m, HIDDEN_DIM), np.float32)
        f = np.empty((m, self.feature_dim), np.float32)
        step = self._gemm_rows
        for a, b in segments:
            np.matmul(z[a:b], self._w1, out=h[a:b])
        h += self._b1
        np.tanh(h, out=h)
        h += (0.5 * sigma)[:, None] * q[:, LATENT_DIM:LATENT_DIM + HIDDEN_DIM]
        for a, b in segments:
            for i in range(a, b, step):
                j = min(i + step, b)
                np.matmul(h[i:j], self._w2, out=f[i:j])
        norm = np.sqrt(np.einsum("ij,ij->i", f, f))
        f *= (self.feature_scale / np.maximum(norm, 1e-6))[:, None]
        f += sigma[:, None] * q[:, LATENT_DIM + HIDDEN_DIM:]
        return f

    def person_latents(self, people: PersonFields | WorldSnapshot, bearing: np.ndarray,
                       has_tie: np.ndarray) -> np.ndarray:
        """(P, LATENT_DIM) float32 latents of persons.

        All rows at once: with tens of people, numpy's per-call cost dominates, so indexing every
        field down to the detected subset first would cost more than it saves.

        Args:
            people: the persons' fields, (P,) or (P, k) each: a :class:`WorldSnapshot`, or
                several lobbies' persons concatenated (the batched sensor).
            bearing: (P,) world-frame direction from the camera to each person [rad].
            has_tie: (P,) bool, the person carries a tie.
        """
        p = bearing.shape[0]
        z = np.empty((p, LATENT_DIM), np.float32)
        z[:, ID] = people.appearance
        z[:, A_FEMALE] = people.genders == "female"
        age = people.age_groups
        z[:, A_CHILD] = age == "child"
        z[:, A_SENIOR] = age == "senior"
        z[:, A_HEIGHT] = people.heights
        z[:, A_TIE] = has_tie
        # Orientation relative to the direction from the person to the camera.
        to_cam = bearing + math.pi
        ang = np.empty((p, 2))
        ang[:, 0] = people.body_yaw
        ang[:, 1] = people.head_yaw
        ang -= to_cam[:, None]
        z[:, P_BODY_COS:P_HEAD_COS + 1:2] = np.cos(ang)
        z[:, P_BODY_SIN:P_HEAD_SIN + 1:2] = np.sin(ang)
        z[:, P_PHONE] = people.phone_raised
        z[:, P_WAVING] = people.waving
        v = people.velocities
        z[:, P_WALKING] = np.minimum(np.hypot(v[:, 0], v[:, 1]), 2.0)
        z[:, P_TALKING] = people.talking
        z[:, P_SITTING] = people.sitting
        z[:, CODE] = self._person_code
        # Gains and offsets per slot (contrast, centring, pose salience) in one pass.
        z *= self._person_gain
        z += self._person_offset
        return z

    def _snapshot_latents(self, snap: WorldSnapshot, view: CameraView) -> np.ndarray:
        """:meth:`person_latents` of every person of ``snap``."""
        p = view.num_persons
        has_tie = np.zeros(p, bool)
        if snap.obj_class.size:
            owners = view.owner_rows[p:][snap.obj_class == CLASS_TIE]
            has_tie[owners[owners >= 0]] = True
        return self.person_latents(snap, view.bearing[:p], has_tie)
