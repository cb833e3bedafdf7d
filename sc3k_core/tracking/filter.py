"""Keeping each object's frame choice along a stream of clouds: a filter over the discrete
hypotheses a frame estimate can be wrong by, weighed by the cloud and by time.

Why: a discrete frame choice is necessarily discontinuous (Dym et al., ICML 2024), so a
near-symmetric object gets front and back swapped on some views whatever the network. A robot
gets a stream, though. For each new estimate the hypotheses are the estimate and its
180-degree turns about the object's own axes (TURNS; the Klein four-group: turning by T_a then
T_b is T_(a xor b)).

What the filter assumes (docs/ARCHITECTURE.md, "The frame decision along a stream"):
- Evidence: the cloud's own say on each hypothesis is the frame scorer's probability of that
  hypothesis' frame (Observation.evidence; pose.frame_confidence of the turned frame). A
  hypothesis the cloud gives less than `rule_out` of the best one's evidence is not applied,
  unless the cloud's own change overrules the scores (below).
- Memory: each track keeps an average of its hypotheses' log-evidence, the past weighted by
  exp(-dt / memory_s) times the chance that the object was not re-placed (below), so at
  camera rate one view does not decide alone, and after a pause or a re-placement the current
  cloud does.
- Motion, a mixture of two stories: the object turned smoothly, by at most
  reach = rate_deg_s * dt between two clouds dt apart, give or take noise_deg of estimate
  jitter (uniform within the reach, a Gaussian fall-off beyond it), or it was re-placed
  (picked and put down in any orientation: uniform over SO(3)). Each hypothesis at angle d
  from the track's last pose gets the log of the mixture's density, with the track's
  re-placement share p as the weight (motion_log_prior). While p is small (a part seen turning
  smoothly, the share at its floor) a 180-degree turn between two clouds at camera rate is all
  but impossible (the track holds); while p is near 1 (a pick cell re-placing the part before
  every cloud) the prior is all but flat, and the cloud's own preference decides. p starts
  at replace_rate on a new object's track (0.9: a new track leans on the cloud far more than
  one that has seen smooth motion) and follows the posterior probability of a re-placement
  after each cloud (an online EM step, memory replace_memory clouds; replaced_share). A cloud
  farther than reach + 3 noise_deg from the track in every hypothesis counts as a
  re-placement, and starts a new track from the cloud alone (keeping p); so does a firing of
  the re-placement test below, and a continuation held by the cloud's change (below) counts
  as smooth motion. Once the reach covers a half turn (1 s at 180 deg/s) every hypothesis is
  as likely whatever p.
- Motion seen in the cloud: when the choice below would turn the raw estimate, two stories
  explain the new cloud: the object turned a little and the estimate flipped (the turn is
  right), or the object was re-placed near a turn of its last pose and the estimate is right.
  Each implies a rotation R_h R_last^T of the object; the last cloud turned by it (each cloud
  about its own centroid) should lie on the current one (a trimmed two-way nearest-neighbour
  distance, motion_fit). When the raw estimate's move explains the change more than
  `motion_check` times better than the turn's, the object was re-placed: a new track starts
  from the cloud alone. A near-symmetric object fits both ways and keeps its track. The
  check is made on the turn that would be published, whichever hypothesis lies nearest the
  last pose (the two differ when the cloud rules the nearest out, or when the evidence
  outweighs the motion prior). After a firing the cloud decides alone:
  the hypothesis with the most evidence, normally the raw estimate.
- The same comparison the other way: when the choice would jump beyond the motion bound's
  reach (reach + 3 noise_deg: a turn faster than rate_deg_s allows; normally because the
  scores rule out the track's continuation, the hypothesis nearest its last pose), the
  continuation's move is compared with the choice's; when it explains the change
  motion_check / (1 - p) times better (the more re-placements the track has seen, the more
  the change must say), the object barely moved and the scores are wrong about this view
  (seen on partial views of near-symmetric parts turning slowly: the scorer swapping front and
  back at 0.99), and the continuation is published (still subject to the re-placement test
  above). Its frame confidence is the scorer's, so a calibrated trust gate (the bundled
  model's) withholds it while the scores disagree.
- Choice: the best evidence-plus-prior among the hypotheses the cloud does not rule out,
  unless the cloud's own change says otherwise (the two comparisons above).
So a pose the cloud determines stays the raw estimate (its turns are ruled out, and its
move explains the change), and only a choice the cloud leaves open follows the track.

Objects are matched to a stream's tracks by position and size, not by instance id (ids from a
segmentation may swap between messages). A turn S about object axis a, through the object's
origin, maps a pose (R, t, s) of the checkpoint's reference to (R S, t, s) and every keypoint p
to t + R S R^T (p - t) (pose.PoseFitter.turned).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from msg_tools.rotation import nearest_rotations
from sc3k_core.geometry import rotation_angle_deg
from sc3k_core.turns import TURNS  # the identity, then the 180-degree turns about x, y, z


_TINY = 1e-12
# bounds of a track's re-placement share: above 0, a hypothesis beyond the reach is never
# impossible; below 1, a stream that starts turning smoothly is seen to (its share decays)
REPLACE_MIN, REPLACE_MAX = 0.01, 0.999


@dataclass(frozen=True)
class TrackerSettings:
    rate_deg_s: float = 180.0  # how fast an object may turn (a robot turning a part in hand)
    # estimate-to-estimate jitter on top of the motion (6 and motion_check 2: chosen on the
    # val split's streams, docs/RESULTS.md, "Choices made on the val split")
    noise_deg: float = 6.0
    # a hypothesis below this share of the best evidence: not applied (1e-4: the frame scorer
    # swaps the front and back of near-symmetric partial views at up to 1 - 5e-4, while the
    # wrong turns of a view that fixes its frame get 1e-6 and less; chosen on the val split's
    # turntables, docs/RESULTS.md, "Choices made on the val split")
    rule_out: float = 1e-4
    memory_s: float = 0.2  # time constant of a track's evidence average
    max_gap_s: float = 1.0  # a longer gap between two clouds of a track ends it
    max_jump: float = 0.5  # object radii: farther from a track's position is another object
    size_tolerance: float = 0.25  # relative radius change still the same object
    # the turn the filter would publish is dropped (the object was re-placed) when the raw
    # estimate's own move explains the cloud's change this many times better than the turn's,
    # and the track's continuation is kept against a choice beyond the motion reach when its
    # move explains the change this many times better than the choice's, divided by 1 - the
    # track's re-placement share (0 = off: the scores and the motion prior alone decide;
    # values under 1 act as 1)
    motion_check: float = 2.0
    motion_points: int = 256  # points of each cloud the motion check compares
    smoothing: float = 0.0  # weight of the previous published keypoints (0 = off)
    # object radii: a keypoint change beyond it restarts the average (0.2: over the natural
    # jitter of fresh noisy views, whose RMS change stays under 0.15 on the val turntables;
    # docs/RESULTS.md, "Choices made on the val split")
    smoothing_gate: float = 0.2
    max_tracks: int = 256  # streams kept; the least recently seen beyond it are forgotten
    # the motion prior is a mixture: an object turns smoothly within the reach, or it was
    # re-placed (picked and put down in any orientation, uniform over SO(3)); the share of
    # re-placed clouds starts at replace_rate on a new object's track and follows what the
    # track's clouds show (an online maximum-likelihood estimate, memory of replace_memory
    # clouds), kept within [REPLACE_MIN, REPLACE_MAX] (0.9 and 3: chosen on the val split's
    # streams, docs/RESULTS.md, "Choices made on the val split")
    replace_rate: float = 0.9
    replace_memory: float = 3.0


# The tracker as keypoint_node runs it by default: smoothing 0.5, a lag of one frame (chosen
# on the val split's streams, docs/RESULTS.md, Streams); the library's own default is off.
NODE_TRACKING = TrackerSettings(smoothing=0.5)


class Observation(NamedTuple):
    """One object's raw estimate as the tracker sees it."""

    R: np.ndarray  # (3, 3) object rotation (pose against the checkpoint's reference)
    position: np.ndarray  # (3,) the object's origin in the input frame
    size: float  # its radius, same units
    evidence: np.ndarray  # (4,) the cloud's probability of R @ TURNS[j], j = 0..3
    # (M, 3) a sample of the cloud about its centroid, in object radii, input frame axes (the
    # motion check); None: no check
    points: np.ndarray | None = None


class TrackDecision(NamedTuple):
    turn: int  # index into TURNS applied to the raw estimate (0 = the raw estimate)
    R: np.ndarray  # (3, 3) object rotation after the turn
    new_track: bool  # this frame started a track
    # ... because the object moved beyond reach of its track, or the motion check called it
    # re-placed
    replaced: bool
    belief: float  # the published hypothesis' share of the allowed averaged evidence
    jump_deg: float  # angle between the published pose and the track's previous one
    replace_share: float  # the track's re-placement share after this cloud
    # (4,) the probability of the published pose turned by TURNS[m] (m = 0: itself), from
    # the track's averaged evidence over the hypotheses the cloud does not rule out: what the
    # stream says about each alternative
    turn_probs: np.ndarray


@dataclass
class _Track:
    R: np.ndarray
    position: np.ndarray
    size: float
    stamp: float
    evidence: np.ndarray  # (4,) averaged log-evidence of R @ TURNS[k]; published: index 0
    points: np.ndarray | None = None  # the last cloud's sample (Observation.points)
    keypoints: np.ndarray | None = None  # the last published (smoothed) keypoints
    rotation: np.ndarray | None = None  # ... and frame (frame-based poses), smoothed too
    frames: int = 1
    # the estimated share of this object's clouds that re-place it (TrackerSettings.replace_rate)
    replace_rate: float = TrackerSettings.replace_rate


def _bounded_share(rate: float) -> float:
    """A re-placement share within [REPLACE_MIN, REPLACE_MAX] (NaN: the prior's start)."""
    rate = float(rate) if np.isfinite(rate) else TrackerSettings.replace_rate
    return float(np.clip(rate, REPLACE_MIN, REPLACE_MAX))


def _log_evidence(obs: Observation) -> np.ndarray:
    """log of the evidence (4,), relative to the best hypothesis (max 0)."""
    log_e = np.log(np.maximum(np.asarray(obs.evidence, np.float64), _TINY))
    return log_e - log_e.max()


@dataclass
class PoseTracker:
    """Tracks per stream (e.g. the camera's frame_id): a list of objects each."""

    settings: TrackerSettings = field(default_factory=TrackerSettings)
    tracks: OrderedDict = field(default_factory=OrderedDict)  # stream -> [_Track], newest last

    def update(self, stream, stamp: float, observations: list) -> list[tuple]:
        """One message's objects (Observations) of `stream` at `stamp` (s) -> a
        (TrackDecision, track) per observation, in order."""
        s = self.settings
        alive = [t for t in self.tracks.pop(stream, []) if 0.0 <= stamp - t.stamp <= s.max_gap_s]
        matched = self._match(alive, observations)  # observation index -> track index
        out = [self._step(alive[matched[i]] if i in matched else None, obs, stamp)
               for i, obs in enumerate(observations)]
        taken = set(matched.values())
        self.tracks[stream] = [t for _, t in out] + [t for j, t in enumerate(alive)
                                                     if j not in taken]
        while len(self.tracks) > s.max_tracks:
            self.tracks.popitem(last=False)
        return out

    def _match(self, tracks: list, observations: list) -> dict:
        """Greedy nearest-first assignment of observations to tracks within max_jump object
        radii and size_tolerance of the track's size -> {observation index: track index}."""
        s = self.settings
        if not tracks or not observations:
            return {}
        pos = np.array([o.position for o in observations], np.float64)  # (O, 3)
        size = np.array([o.size for o in observations], np.float64)  # (O,)
        t_pos = np.array([t.position for t in tracks])  # (T, 3)
        t_size = np.array([t.size for t in tracks])  # (T,)
        dist = np.linalg.norm(pos[:, None] - t_pos[None], axis=-1)  # (O, T)
        same_size = np.abs(size[:, None] / np.maximum(t_size, _TINY)[None] - 1.0) \
            <= s.size_tolerance
        near = dist <= s.max_jump * np.maximum(size[:, None], t_size[None])
        key = dist / np.maximum(size, _TINY)[:, None]
        out: dict = {}
        for i, j in sorted(zip(*np.nonzero(same_size & near)), key=lambda ij: key[ij]):
            if i not in out and j not in out.values():
                out[int(i)] = int(j)
        return out

    def _step(self, track: _Track | None, obs: Observation, stamp: float):
        s = self.settings
        log_e = _log_evidence(obs)
        hyps = np.asarray(obs.R)[None] @ TURNS  # (4, 3, 3)
        allowed = log_e >= np.log(max(s.rule_out, _TINY))
        rate = _bounded_share(s.replace_rate) if track is None else track.replace_rate
        if track is not None:
            dt = stamp - track.stamp
            reach = s.rate_deg_s * dt
            horizon = reach + 3.0 * s.noise_deg  # beyond it in every hypothesis: moved
            # (4, 4) angles from each hypothesis to each of the track's; TURNS[0] = I, so
            # column 0 is the angle to the track's last pose
            to_hyps = rotation_angle_deg(hyps[:, None], (track.R[None] @ TURNS)[None])
            to_track = to_hyps[:, 0]
            if to_track.min() <= horizon:
                past = track.evidence[to_hyps.argmin(1)]  # the track's nearest hypothesis
                # the evidence memory belongs to the smooth branch: a re-placed object's
                # past views say nothing about its new orientation
                weight = float(np.exp(-dt / max(s.memory_s, _TINY))) * (1.0 - rate)
                avg = weight * past + (1.0 - weight) * log_e
                avg -= avg.max()
                prior = motion_log_prior(to_track, reach, s.noise_deg, rate)
                choice = int(np.argmax(np.where(allowed, avg + prior, -np.inf)))
                out_of_reach = bool(to_track[choice] > horizon)
                turn, replaced = self._motion_says(track, obs, hyps, choice,
                                                   int(np.argmin(to_track)), out_of_reach, rate)
                if not replaced:
                    # a held continuation: the cloud's change says the object barely moved, a
                    # smooth-motion cloud (as a firing of the check is a re-placement); the
                    # scores, which ruled it out, would read it as a re-placement
                    seen = 0.0 if turn != choice else \
                        replaced_share(np.where(allowed, avg, -np.inf), prior, rate)
                    track.replace_rate = self._followed(rate, seen)
                    return self._decided(track, obs, hyps, avg, allowed, turn, stamp, False,
                                         jump=float(to_track[turn]))
            rate = self._followed(rate, 1.0)  # moved beyond reach, or re-placed by the check
        turn = int(np.argmax(log_e))
        fresh = _Track(hyps[turn].copy(), np.asarray(obs.position, np.float64), float(obs.size),
                       stamp, log_e, replace_rate=rate)
        return self._decided(fresh, obs, hyps, log_e, allowed, turn, stamp, True,
                             track is not None)

    def _followed(self, rate: float, seen: float) -> float:
        """A track's re-placement share after one more cloud whose share was `seen` (the
        posterior probability that this cloud re-placed the object; 1 when it moved beyond
        reach): the online EM step of the mixture's weight, memory replace_memory clouds."""
        if not np.isfinite(seen):
            return rate
        step = 1.0 / max(1.0, self.settings.replace_memory)
        return _bounded_share(rate + step * (seen - rate))

    def _motion_says(self, track: _Track, obs: Observation, hyps: np.ndarray, turn: int,
                     near: int, out_of_reach: bool, rate: float) -> tuple[int, bool]:
        """What the cloud's change since the track's last cloud says about the filter's choice
        `turn`, given the track's continuation `near` (the hypothesis nearest its last pose;
        within the motion bound's reach) and whether the choice lies beyond that reach
        -> (the turn to publish, whether the object was re-placed). Each hypothesis h implies
        the move R_h R_last^T; motion_fit says how well each explains the change.
        - The choice jumps beyond the reach (normally because the scores rule the
          continuation out; the evidence memory can add to it) and the continuation is a turn
          of the raw estimate: if the continuation's move explains the change
          motion_check / (1 - rate) times better than the choice's (rate: the track's
          re-placement share), the object barely moved and the scores are wrong about this
          view (a near-symmetric part seen turning): the continuation is published.
        - The turn to publish is a turn of the raw estimate: if the raw estimate's move
          explains the change motion_check times better, the object was re-placed (a new
          track starts).
        No check when neither applies, with the check off, or without samples."""
        s = self.settings
        hold = out_of_reach and near not in (0, turn)
        if not (hold or turn != 0) or s.motion_check <= 0 or obs.points is None \
                or track.points is None:
            return turn, False
        asked = sorted({0, turn} | ({near} if hold else set()))
        fit = dict(zip(asked, motion_fit(track.points, obs.points,
                                         hyps[asked] @ track.R.T)))
        # a factor under 1 would overturn every choice: 1 is the strictest check
        k = max(1.0, s.motion_check)
        # holding overrules the cloud's scores on the smooth branch's word: the more of the
        # track's clouds were re-placements, the more the change must say
        if hold and fit[turn] > k / (1.0 - rate) * fit[near] + _TINY:
            turn = near
        # a published turn of the raw estimate, held or chosen, still answers to the raw
        # estimate's own move (when the choice was the raw estimate itself, it cannot fire)
        return turn, bool(turn != 0 and fit[turn] > k * fit[0] + _TINY)

    def _decided(self, track: _Track, obs: Observation, hyps, evidence: np.ndarray,
                 allowed: np.ndarray, turn: int, stamp: float, new: bool,
                 replaced: bool = False, jump: float = 0.0):
        """Record the published hypothesis `turn` on the track -> (TrackDecision, track);
        jump: its angle to the track's previous pose (0 on a new track)."""
        p = np.where(allowed, np.exp(evidence - evidence.max()), 0.0)
        track.R, track.stamp = hyps[turn].copy(), stamp
        track.position, track.size = np.asarray(obs.position, np.float64), float(obs.size)
        track.points = obs.points
        # re-indexed to the published pose: its turn m is obs.R @ TURNS[turn ^ m]
        track.evidence = evidence[[turn ^ m for m in range(4)]]
        track.frames = 1 if new else track.frames + 1
        if new:
            track.keypoints = track.rotation = None
        p = p / p.sum()
        return TrackDecision(turn, hyps[turn], new, replaced, float(p[turn]), jump,
                             track.replace_rate, p[[turn ^ m for m in range(4)]]), track

    def smooth(self, track: _Track, keypoints: np.ndarray, size: float,
               rotation: np.ndarray | None = None):
        """The keypoints (K, 3) (and frame rotation (3, 3), for frame-based poses) to publish
        on `track` after a decision: the exponential average with its previous ones
        (smoothing w: w x previous + (1 - w) x new; rotations averaged and brought back onto
        SO(3)), or the new ones as they are when smoothing is off, on a track's first frame,
        or beyond the gate (a real move: the average restarts there). -> (keypoints, rotation)."""
        prev, out, rot = track.keypoints, keypoints, rotation
        w = self.settings.smoothing
        if w > 0 and prev is not None and prev.shape == keypoints.shape:
            rms = float(np.sqrt(((keypoints - prev) ** 2).sum(1).mean()))
            if rms <= self.settings.smoothing_gate * size:
                out = w * prev + (1.0 - w) * keypoints
                if rotation is not None and track.rotation is not None:
                    rot = nearest_rotations(w * track.rotation + (1.0 - w) * rotation)
        track.keypoints = np.array(out, np.float64)
        track.rotation = None if rot is None else np.array(rot, np.float64)
        return out, rot


def ball_share(radius_deg: float) -> float:
    """The share of SO(3) (Haar measure) within radius_deg of a rotation: the probability that
    a uniformly random rotation's angle is at most that, (theta - sin theta) / pi."""
    theta = np.radians(min(max(radius_deg, 0.0), 180.0))
    return float((theta - np.sin(theta)) / np.pi)


def motion_log_prior(to_track: np.ndarray, reach: float, noise_deg: float,
                     rate: float) -> np.ndarray:
    """Log-density (against the uniform density on SO(3)) of each hypothesis' move under the
    motion mixture -> (H,). to_track (H,): each hypothesis' angle to the track's last pose
    (deg); reach: how far the object may have turned since (deg); rate: the share of
    re-placements. Smooth motion: uniform within the reach, a Gaussian fall-off of noise_deg
    beyond it, normalised (about: the fall-off is not a ball's edge) over the ball of radius
    reach + noise_deg; a re-placement: uniform.
    log((1 - rate) smooth + rate): a hypothesis beyond the reach costs at most log(rate)
    against the uniform, so a cloud whose scores are sure enough can still overrule the track
    when re-placements are common, and almost never when they are rare."""
    beyond = np.maximum(0.0, np.asarray(to_track, np.float64) - reach)
    smooth = np.exp(-beyond ** 2 / (2.0 * max(noise_deg, _TINY) ** 2)) \
        / max(ball_share(reach + noise_deg), _TINY)
    return np.log((1.0 - rate) * smooth + rate)


def replaced_share(log_evidence: np.ndarray, log_prior: np.ndarray, rate: float) -> float:
    """The posterior probability that the object was re-placed, given each hypothesis'
    log-evidence (H,) (-inf: ruled out) and motion_log_prior (H,): the re-placement
    component's share of the evidence-weighted mixture, rate sum(e) / sum(e f)."""
    e = np.exp(log_evidence - np.max(log_evidence))
    return float(rate * e.sum() / max(float((e * np.exp(log_prior)).sum()), _TINY))


def motion_fit(previous: np.ndarray, current: np.ndarray, moves: np.ndarray,
               keep: float = 0.3) -> np.ndarray:
    """How well each rigid move explains a cloud's change -> (H,) distances, object radii.

    previous (M, 3), current (N, 3): samples of two clouds of one object, each about its own
    centroid; moves (H, 3, 3): rotations of the object. For each move, the mean of the smallest
    `keep` share of nearest-neighbour distances, both ways (previous moved -> current, and
    current -> previous moved): trimmed, because two partial views share only part of the
    surface and a fresh sampling never repeats a point. One (H, M, N) distance matrix gives
    both ways (brute force: at a few hundred points faster than building KD-trees). In float32:
    distances of a few hundredths of a radius need no more, and it took a fifth of the float64
    time on the AVX2 EPYC (256 x 256 points)."""
    # the samples are in object radii (|p| <= ~1), where float32 keeps ~1e-7 of d2
    prev, cur = np.asarray(previous, np.float32), np.asarray(current, np.float32)
    H, M, N = len(moves), len(prev), len(cur)
    # |R p - c|^2 = |p|^2 + |c|^2 - 2 (R p).c (a rotation keeps |p|), as one product of
    # [R p, |p|^2, 1] and [-2 c, 1, |c|^2]: no (H, M, N) temporaries for the sums
    a = np.empty((H, M, 5), np.float32)
    a[..., :3] = prev @ np.asarray(moves, np.float32).transpose(0, 2, 1)
    a[..., 3], a[..., 4] = (prev ** 2).sum(-1), 1.0
    b = np.empty((5, N), np.float32)
    b[:3], b[3], b[4] = -2.0 * cur.T, 1.0, (cur ** 2).sum(-1)
    d2 = (a.reshape(H * M, 5) @ b).reshape(H, M, N)  # squared distances
    there = np.sqrt(np.maximum(d2.min(2), 0.0))  # (H, M)
    back = np.sqrt(np.maximum(d2.min(1), 0.0))  # (H, N)

    def trimmed(d: np.ndarray) -> np.ndarray:  # (H, P) -> (H,)
        k = max(1, int(keep * d.shape[1]))
        return np.partition(d, k - 1, axis=1)[:, :k].mean(1)
    return 0.5 * (trimmed(there) + trimmed(back)).astype(np.float64)


def observation(estimate, poses, cloud=None, max_points: int = 256) -> Observation:
    """The tracker's view of an estimator.Estimate: its object pose (poses: the pose
    interface, pose.PoseFitter), position, radius, the cloud's evidence for each turn (the
    frame scorer's probability of each turned frame; no scorer: no evidence, all equal) and,
    given the estimate's PreparedCloud, a fixed sample of max_points of it for the motion
    check."""
    from sc3k_core.inference.pose import frame_confidences
    from sc3k_core.preprocess import strided_indices
    obj = poses.object_pose(estimate)
    points = None
    if cloud is not None and max_points > 0:
        # the prepared cloud is already in object radii, input frame axes; centred on the
        # sample's own centroid, not the pose's origin: the origin comes from the keypoints
        # and jumps with a flipped estimate (0.1 object radii on a partial view), which the
        # comparison would read as a bad fit of the right hypothesis
        pts = cloud.points[strided_indices(len(cloud.points), max_points)].astype(np.float64)
        points = pts - pts.mean(0)
    if estimate.frame is None:
        evidence = np.full(4, 0.25)
    else:
        evidence = frame_confidences(estimate.frame_probs, estimate.frame_candidates,
                                     estimate.frame @ TURNS)
    return Observation(obj.R, obj.t, float(estimate.normalization.scale), evidence, points)


def track_estimates(tracker: PoseTracker, poses, stream, stamp: float, estimates: list,
                    clouds: list | None = None, settings=None) -> tuple[list, list]:
    """The estimates (estimator.Estimate) of one message's objects on `stream` at `stamp` (s)
    through the tracker -> (the estimates to publish, TrackDecisions). poses: the pose
    interface (pose.PoseFitter: object_pose, turned_many, refit); clouds: each estimate's
    PreparedCloud (the motion check; None: no check); settings: the estimator settings the
    message runs on (a turned hypothesis' pose confidence). With smoothing the published
    keypoints are each track's average and the poses are refitted to them in one call."""
    n = tracker.settings.motion_points if tracker.settings.motion_check > 0 else 0
    clouds = clouds if clouds is not None else [None] * len(estimates)
    steps = tracker.update(stream, stamp, [observation(e, poses, c, n)
                                           for e, c in zip(estimates, clouds, strict=True)])
    outs, refit = list(estimates), []
    turned = [k for k, (d, _) in enumerate(steps) if d.turn != 0]
    for k, moved in zip(turned, poses.turned_many([estimates[k] for k in turned],
                                                  [TURNS[steps[k][0].turn] for k in turned],
                                                  settings)):
        outs[k] = moved
    for k, (estimate, (_, track)) in enumerate(zip(estimates, steps)):
        out = outs[k]
        if tracker.settings.smoothing > 0:
            keypoints, rotation = tracker.smooth(track, out.keypoints,
                                                 estimate.normalization.scale, out.rotation)
            if keypoints is not out.keypoints:
                outs[k] = out._replace(keypoints=keypoints, rotation=rotation)
                refit.append(k)
    for k, moved in zip(refit, poses.refit([outs[k] for k in refit])):
        outs[k] = moved
    # the alternatives' probabilities a published pose announces are the stream's
    outs = [o._replace(turn_probs=d.turn_probs) for o, (d, _) in zip(outs, steps)]
    return outs, [d for d, _ in steps]
