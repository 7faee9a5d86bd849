"""Replay memory that stores every camera frame once.

A transition (s, a_agent, a_teacher, r, s', done) of a frame-stacked
observation would cost 2 * stack frames if stored naively. Here the memory
is a ring of single frames, one per environment step, with the goal vector,
the actions and the reward of the step that *left* that frame:

    slot t:  frame_t, goal_t, a_t, teacher_t (and its velocity), r_t, terminated_t, has_next_t, episode_start_t

The stack of an observation is rebuilt from `stack` frames ending at its
slot, `spacing` slots apart (positions p, p - spacing, p - 2 spacing, ...,
as `FrameStack` with the same spacing stacks them). Frames before the episode's first frame are not part of the episode:
they are replaced by that first frame, which is what `FrameStack.reset`
does (it fills the stack with the first frame). s' is the stack ending one
slot later. Positions are absolute step counters (slot = position % capacity),
so wrap-around is just arithmetic: a transition is valid while its oldest
needed frame and its s' are still in the ring.

Augmentation (brightness and Gaussian noise per frame) is applied when a
batch is sampled, never to what is stored.

Learning from demonstrations (method d3qn-lfd) keeps its replay in two
partitions, `DemoReplay`: the teacher's demonstrations in a `FrameReplay`
made with `overwrite=False` (sized to hold all of them, frozen once they are
collected: a write after that, or one that would wrap, raises), and the
agent's own transitions in an ordinary ring. Each minibatch draws a fixed
share from the demonstrations (`demo_fraction`, rounded) and marks them in
`Batch.demo`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Batch:
    """A sampled minibatch; images are uint8 (B, stack*3, S, S) unless augmented (then float32 in 0..255)."""

    obs_image: np.ndarray
    obs_goal: np.ndarray
    action: np.ndarray  # int64 (B, 2)
    teacher: np.ndarray  # int64 (B, 2)
    reward: np.ndarray  # float32 (B,)
    next_image: np.ndarray
    next_goal: np.ndarray
    terminated: np.ndarray  # float32 (B,), 1 when s' is terminal (no bootstrap)
    positions: np.ndarray  # int64 (B,), absolute positions of s (for tests and debugging)
    teacher_velocity: np.ndarray | None = None  # float32 (B, 2): the teacher's continuous velocity of s, / max speed
    demo: np.ndarray | None = None  # bool (B,): drawn from the demonstrations (DemoReplay); None: not partitioned


class FrameReplay:
    """Ring of single uint8 frames with episode boundaries; see the module docstring."""

    def __init__(self, capacity: int, frame_shape: tuple[int, int, int], stack: int, goal_dim: int = 2,
                 n_heads: int = 2, spacing: int = 1, overwrite: bool = True):
        if spacing < 1:
            raise ValueError(f"FrameReplay: spacing {spacing} must be >= 1")
        self.span = (int(stack) - 1) * int(spacing) + 1  # frames from the oldest stacked one to the newest
        if capacity < self.span + 2:
            raise ValueError(f"FrameReplay: capacity {capacity} must exceed the stack's span {self.span} + 1")
        self.capacity = int(capacity)
        self.stack = int(stack)
        self.spacing = int(spacing)
        self.frame_shape = tuple(frame_shape)
        self.frames = np.zeros((capacity, *frame_shape), dtype=np.uint8)
        self.goals = np.zeros((capacity, goal_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, n_heads), dtype=np.int64)
        self.teacher = np.zeros((capacity, n_heads), dtype=np.int64)
        self.teacher_velocity = np.full((capacity, n_heads), np.nan, dtype=np.float32)  # NaN: not given
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.bool_)
        self.has_next = np.zeros(capacity, dtype=np.bool_)
        self.episode_start = np.zeros(capacity, dtype=np.int64)  # absolute position of the episode's first frame
        self.next_pos = 0  # absolute position the next frame goes to
        self._episode_first = -1  # absolute position of the current episode's first frame
        self._open = False  # a frame is waiting for the step that leaves it
        self.overwrite = bool(overwrite)  # False: a write that would wrap onto the oldest frame raises
        self.frozen = False  # True after freeze(): no more writes
        self.transitions_added = 0  # add_step calls so far (cheap; num_transitions() counts what is still valid)

    # -- writing -------------------------------------------------------------------------------

    def freeze(self) -> None:
        """No more writes: start_episode and add_step raise from now on (the demonstrations, once collected)."""
        self.frozen = True

    def _write_frame(self, frame: np.ndarray, goal: np.ndarray) -> None:
        if self.frozen:
            raise RuntimeError("FrameReplay: frozen (the demonstrations are complete): nothing more is written")
        if not self.overwrite and self.next_pos >= self.capacity:
            raise RuntimeError(f"FrameReplay: full at {self.capacity} frames, and this memory is never overwritten")
        if frame.shape != self.frame_shape or frame.dtype != np.uint8:
            raise ValueError(f"FrameReplay: frame must be uint8 {self.frame_shape}, got {frame.dtype} {frame.shape}")
        slot = self.next_pos % self.capacity
        self.frames[slot] = frame
        self.goals[slot] = goal
        self.has_next[slot] = False
        self.terminated[slot] = False
        self.episode_start[slot] = self._episode_first
        self.next_pos += 1
        self._open = True

    def start_episode(self, frame: np.ndarray, goal: np.ndarray) -> None:
        """The first observation of an episode: its newest frame (3, S, S) and goal features."""
        self._episode_first = self.next_pos
        self._write_frame(frame, goal)

    def add_step(self, action, teacher, reward: float, next_frame: np.ndarray, next_goal: np.ndarray,
                 terminated: bool, teacher_velocity=None) -> None:
        """The step that left the last frame: actions taken, reward, and the newest frame of s'.

        `terminated` is true only for a real end (goal, collision); a time limit is not terminal.
        `teacher_velocity` belongs to s (the state that step left), like `teacher`: the continuous velocity the
        teacher's levels come from, for fuzzy imitation targets.
        """
        if not self._open:
            raise RuntimeError("FrameReplay: add_step before start_episode")
        if self.frozen:
            raise RuntimeError("FrameReplay: frozen (the demonstrations are complete): nothing more is written")
        slot = (self.next_pos - 1) % self.capacity
        self.actions[slot] = action
        self.teacher[slot] = teacher
        self.teacher_velocity[slot] = np.nan if teacher_velocity is None else teacher_velocity
        self.rewards[slot] = reward
        self.terminated[slot] = bool(terminated)
        self._write_frame(next_frame, next_goal)
        self.has_next[slot] = True  # after the write: the s' slot is never the s slot (capacity > 1)
        self.transitions_added += 1

    # -- reading -------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Frames held (not transitions)."""
        return min(self.next_pos, self.capacity)

    def stack_indices(self, positions: np.ndarray) -> np.ndarray:
        """Absolute positions (B, stack) of the frames of the observations at `positions`, oldest first."""
        positions = np.asarray(positions, dtype=np.int64)
        offsets = np.arange(-self.stack + 1, 1, dtype=np.int64) * self.spacing
        idx = positions[:, None] + offsets[None, :]
        first = self.episode_start[positions % self.capacity]
        return np.maximum(idx, first[:, None])

    def stacks(self, positions: np.ndarray) -> np.ndarray:
        """uint8 (B, stack*3, S, S): the frame stacks of the observations at `positions`."""
        idx = self.stack_indices(positions) % self.capacity
        frames = self.frames[idx]  # (B, stack, 3, S, S)
        b = frames.shape[0]
        return frames.reshape(b, self.stack * self.frame_shape[0], *self.frame_shape[1:])

    def valid(self, positions: np.ndarray) -> np.ndarray:
        """Whether a transition from each absolute position can be sampled."""
        positions = np.asarray(positions, dtype=np.int64)
        oldest_held = self.next_pos - self.capacity
        slots = positions % self.capacity
        in_ring = (positions >= max(oldest_held, 0)) & (positions + 1 < self.next_pos)
        first = self.episode_start[slots]
        oldest_needed = np.maximum(positions - self.span + 1, first)
        return in_ring & self.has_next[slots] & (oldest_needed >= oldest_held)

    def num_transitions(self) -> int:
        lo = max(self.next_pos - self.capacity, 0)
        return int(self.valid(np.arange(lo, self.next_pos)).sum())

    def sample(self, batch_size: int, rng: np.random.Generator, need_next: bool = True) -> Batch:
        """A minibatch of valid transitions; need_next=False leaves next_image empty (imitation alone reads no s')."""
        lo = max(self.next_pos - self.capacity, 0)
        hi = self.next_pos - 1  # the newest frame has no transition yet
        if hi <= lo:
            raise ValueError("FrameReplay: nothing to sample yet")
        chosen = np.empty(0, dtype=np.int64)
        for _ in range(100):
            cand = rng.integers(lo, hi, size=2 * batch_size)
            chosen = np.concatenate([chosen, cand[self.valid(cand)]])
            if len(chosen) >= batch_size:
                break
        else:
            raise ValueError("FrameReplay: too few valid transitions to sample a batch")
        pos = chosen[:batch_size]
        slots = pos % self.capacity
        nxt = pos + 1
        return Batch(
            obs_image=self.stacks(pos),
            obs_goal=self.goals[slots].copy(),
            action=self.actions[slots].copy(),
            teacher=self.teacher[slots].copy(),
            reward=self.rewards[slots].copy(),
            next_image=self.stacks(nxt) if need_next else np.empty((0,), np.uint8),
            next_goal=self.goals[nxt % self.capacity].copy(),
            terminated=self.terminated[slots].astype(np.float32),
            positions=pos,
            teacher_velocity=self.teacher_velocity[slots].copy(),
        )


def concat_batches(batches: list[Batch]) -> Batch:
    """One Batch of several, in order (their `demo` marks kept; a part without marks counts as not demonstrated)."""
    if len(batches) == 1:
        return batches[0]
    out = {}
    for f in dataclasses.fields(Batch):
        parts = [getattr(b, f.name) for b in batches]
        if f.name == "demo":
            parts = [np.zeros(len(b.reward), bool) if d is None else d for b, d in zip(batches, parts)]
        elif f.name == "teacher_velocity" and any(p is None for p in parts):
            parts = [np.full((len(b.reward), b.teacher.shape[1]), np.nan, np.float32) if p is None else p
                     for b, p in zip(batches, parts)]
        out[f.name] = np.concatenate(parts)
    return Batch(**out)


class DemoReplay:
    """The replay of learning from demonstrations: a demonstrations partition and the agent's own ring.

    `demos` holds the teacher's demonstrations for the whole run: a `FrameReplay(overwrite=False)` (it refuses a
    write that would wrap) that is frozen once collected, so no transition of it is ever overwritten. `agent` is
    an ordinary ring of the agent's own transitions. A minibatch of B draws `demo_share(B)` transitions from the
    demonstrations, uniformly, and the rest from the agent's ring, uniformly: round(demo_fraction * B) once the
    agent's ring holds at least B transitions, all B before that (pre-training, the first self-play steps).
    The drawn demonstrations are marked in `Batch.demo` (they come first).
    """

    def __init__(self, demos: FrameReplay, agent: FrameReplay, demo_fraction: float):
        if demos.overwrite:
            raise ValueError("DemoReplay: the demonstrations need a FrameReplay that is never overwritten "
                             "(overwrite=False)")
        if not 0.0 <= demo_fraction <= 1.0:
            raise ValueError(f"DemoReplay: demo_fraction must lie in [0, 1], got {demo_fraction}")
        self.demos, self.agent, self.demo_fraction = demos, agent, float(demo_fraction)

    def demo_share(self, batch_size: int) -> int:
        """How many of a minibatch of `batch_size` come from the demonstrations."""
        if self.agent.transitions_added < batch_size:
            return batch_size
        return int(math.floor(self.demo_fraction * batch_size + 0.5))

    def sample(self, batch_size: int, rng: np.random.Generator, need_next: bool = True) -> Batch:
        n_demo = self.demo_share(batch_size)
        parts = []
        if n_demo > 0:
            b = self.demos.sample(n_demo, rng, need_next)
            b.demo = np.ones(n_demo, bool)
            parts.append(b)
        if batch_size - n_demo > 0:
            b = self.agent.sample(batch_size - n_demo, rng, need_next)
            b.demo = np.zeros(batch_size - n_demo, bool)
            parts.append(b)
        return concat_batches(parts)


_NOISE_BANK_SIZE = 1 << 22
"""Normal samples kept for augmentation noise (16 MB): a batch takes a random window of them."""
_noise_bank = None
_noise_bank_std = None


def _noise_window(n: int, std: float, generator=None):
    """n normal values of standard deviation `std`: a random window of a bank drawn once from torch's (seeded)
    generator and kept scaled by `std` (so that the noise costs no pass of its own).

    Drawing 2 x 660k fresh normals per update cost 10 of its 28 ms on this CPU; a window at a random offset
    is as good for augmentation and costs nothing.
    """
    import torch

    global _noise_bank, _noise_bank_std
    if _noise_bank is None or _noise_bank.numel() < 2 * n:
        _noise_bank, _noise_bank_std = torch.randn(max(_NOISE_BANK_SIZE, 2 * n), generator=generator), 1.0
    if _noise_bank_std != std:
        _noise_bank.mul_(std / _noise_bank_std)
        _noise_bank_std = std
    start = int(torch.randint(0, _noise_bank.numel() - n + 1, (1,), generator=generator))
    return _noise_bank[start:start + n]


def augment_torch(images, stack: int, brightness: tuple[float, float] = (0.7, 1.3), noise_std: float = 5.0,
                  generator=None):
    """Per-frame brightness x U(lo, hi) and Gaussian noise (std in 0..255 units): uint8 tensor in, float32 in
    [0, 255] out, laid out channels-last as the learner's networks are. `images` is (B, stack*3, S, S); each of
    the `stack` frames of each sample gets its own factor.

    Two passes over the float batch: x * factor + noise in one `addcmul`, then the clamp written straight into
    the channels-last result. Five (convert, scale, add, clamp, transpose) took 6.5 ms on a (32, 12, 48, 48)
    batch on this CPU; these take 2.4 (docs/training.md, throughput).
    """
    import torch

    b, c, h, w = images.shape
    x = images.to(torch.float32).view(b, stack, c // stack, h, w)
    lo, hi = brightness
    factors = torch.empty(b, stack, 1, 1, 1).uniform_(lo, hi, generator=generator) if hi > lo or lo != 1.0 else None
    if noise_std > 0:
        noise = _noise_window(x.numel(), noise_std, generator).view(x.shape)
        x = torch.addcmul(noise, x, factors) if factors is not None else x.add_(noise)
    elif factors is not None:
        x.mul_(factors)
    out = torch.empty((b, c, h, w), memory_format=torch.channels_last)
    return torch.clamp(x.view(b, c, h, w), 0.0, 255.0, out=out)
