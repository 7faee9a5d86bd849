"""The replay memory: frames stored once, stacks rebuilt by index across episode starts and ring wrap."""

import numpy as np
import pytest

from tello_npe.learn.memory import FrameReplay, augment_torch

S = 4  # frame side
STACK = 3


def frame(tag: int) -> np.ndarray:
    """A frame whose every pixel is `tag` (mod 256), so a rebuilt stack says which frames it holds."""
    return np.full((3, S, S), tag % 256, dtype=np.uint8)


def tags(stack: np.ndarray) -> list[int]:
    return [int(stack[3 * k, 0, 0]) for k in range(stack.shape[0] // 3)]


class ReferenceStack:
    """What the environment's FrameStack produces: the first frame fills the stack."""

    def __init__(self, depth):
        self.depth = depth

    def reset(self, t):
        self.frames = [t] * self.depth
        return list(self.frames)

    def push(self, t):
        self.frames = self.frames[1:] + [t]
        return list(self.frames)


def fill(replay: FrameReplay, episode_lengths: list[int]):
    """Run episodes through the memory; return {absolute position: (stack tags, next stack tags, terminated)}."""
    ref = ReferenceStack(replay.stack)
    expected = {}
    tag = 0
    for length in episode_lengths:
        obs = ref.reset(tag)
        replay.start_episode(frame(tag), np.array([tag, 0], np.float32))
        for k in range(length):
            pos = replay.next_pos - 1
            tag += 1
            nxt = ref.push(tag)
            terminated = k == length - 1
            replay.add_step([k % 5, 1], [2, k % 5], float(tag), frame(tag), np.array([tag, 0], np.float32), terminated)
            expected[pos] = (obs, nxt, terminated)
            obs = nxt
        tag += 1
    return expected


def test_stacks_match_frame_stack_at_episode_starts():
    replay = FrameReplay(capacity=100, frame_shape=(3, S, S), stack=STACK)
    expected = fill(replay, [1, 2, 5, 3])
    for pos, (obs, nxt, terminated) in expected.items():
        assert replay.valid(np.array([pos]))[0]
        assert tags(replay.stacks(np.array([pos]))[0]) == [t % 256 for t in obs]
        assert tags(replay.stacks(np.array([pos + 1]))[0]) == [t % 256 for t in nxt]
    # the last frame of each episode starts no transition
    terminal_frames = [p + 1 for p, (_, _, term) in expected.items() if term]
    assert not replay.valid(np.array(terminal_frames)).any()
    assert replay.num_transitions() == 1 + 2 + 5 + 3


def test_first_stack_of_episode_repeats_first_frame():
    replay = FrameReplay(capacity=50, frame_shape=(3, S, S), stack=4)
    fill(replay, [3, 3])
    # second episode starts at position 4 (3 steps + 1 frame); tags continue 4..7
    assert tags(replay.stacks(np.array([4]))[0]) == [4, 4, 4, 4]
    assert tags(replay.stacks(np.array([5]))[0]) == [4, 4, 4, 5]
    assert tags(replay.stacks(np.array([7]))[0]) == [4, 5, 6, 7]


def test_wrap_around_keeps_only_complete_transitions():
    cap = 10
    replay = FrameReplay(capacity=cap, frame_shape=(3, S, S), stack=STACK)
    expected = fill(replay, [6, 7, 4])  # 20 frames through a ring of 10
    assert replay.next_pos == 20
    lo = replay.next_pos - cap
    for pos, (obs, nxt, _) in expected.items():
        ok = replay.valid(np.array([pos]))[0]
        needs = min(max(pos - STACK + 1, 0), pos)  # oldest frame the stack needs (before episode clamping)
        if pos < lo:
            assert not ok, pos  # overwritten
            continue
        # frames needed are those of the stack, clamped to the episode's first frame
        if ok:
            assert tags(replay.stacks(np.array([pos]))[0]) == [t % 256 for t in obs]
            assert tags(replay.stacks(np.array([pos + 1]))[0]) == [t % 256 for t in nxt]
        else:
            oldest = replay.stack_indices(np.array([pos]))[0, 0]
            assert oldest < lo, (pos, needs)
    rng = np.random.default_rng(0)
    batch = replay.sample(32, rng)
    for i, pos in enumerate(batch.positions):
        obs, nxt, terminated = expected[int(pos)]
        assert tags(batch.obs_image[i]) == [t % 256 for t in obs]
        assert tags(batch.next_image[i]) == [t % 256 for t in nxt]
        assert batch.terminated[i] == float(terminated)
        assert batch.reward[i] == nxt[-1]  # reward was the tag of s'
        assert batch.obs_goal[i, 0] == obs[-1] and batch.next_goal[i, 0] == nxt[-1]


def test_sampled_batch_fields():
    replay = FrameReplay(capacity=64, frame_shape=(3, S, S), stack=STACK)
    fill(replay, [10, 10])
    batch = replay.sample(16, np.random.default_rng(1))
    assert batch.obs_image.shape == (16, 3 * STACK, S, S) and batch.obs_image.dtype == np.uint8
    assert batch.action.shape == (16, 2) and batch.teacher.shape == (16, 2)
    assert batch.action.dtype == np.int64
    # teacher column 1 and action column 0 both hold the step index k
    assert np.array_equal(batch.action[:, 0], batch.teacher[:, 1])


def test_memory_is_one_frame_per_step():
    replay = FrameReplay(capacity=1000, frame_shape=(3, 64, 64), stack=4)
    assert replay.frames.nbytes == 1000 * 3 * 64 * 64


def test_errors():
    replay = FrameReplay(capacity=10, frame_shape=(3, S, S), stack=STACK)
    with pytest.raises(RuntimeError):
        replay.add_step([0, 0], [0, 0], 0.0, frame(1), np.zeros(2, np.float32), False)
    with pytest.raises(ValueError, match="uint8"):
        replay.start_episode(np.zeros((3, S, S), np.float32), np.zeros(2, np.float32))
    with pytest.raises(ValueError):
        FrameReplay(capacity=3, frame_shape=(3, S, S), stack=STACK)


def test_augment_brightness_and_noise():
    import torch

    torch.manual_seed(0)
    images = torch.full((64, 12, 8, 8), 100, dtype=torch.uint8)
    out = augment_torch(images, stack=4, brightness=(0.7, 1.3), noise_std=0.0).numpy()
    per_frame = out.reshape(64, 4, 3, 8, 8)
    # one factor per frame: constant within a frame, different between frames
    assert np.allclose(per_frame.std(axis=(2, 3, 4)), 0.0, atol=1e-3)
    factors = per_frame[:, :, 0, 0, 0] / 100.0
    assert factors.min() >= 0.7 - 1e-6 and factors.max() <= 1.3 + 1e-6
    assert factors.std() > 0.1
    noisy = augment_torch(images, stack=4, brightness=(1.0, 1.0), noise_std=5.0).numpy()
    again = augment_torch(images, stack=4, brightness=(1.0, 1.0), noise_std=5.0).numpy()
    assert abs(float((noisy - 100).std()) - 5.0) < 0.3 and abs(float((noisy - 100).mean())) < 0.3
    assert not np.allclose(noisy, again)  # fresh noise for every batch
    assert noisy.dtype == np.float32 and noisy.min() >= 0 and noisy.max() <= 255
    assert int(images.max()) == 100  # the stored batch is untouched
    dark = augment_torch(torch.zeros((4, 3, 8, 8), dtype=torch.uint8), stack=1, noise_std=50.0).numpy()
    assert dark.min() == 0.0 and dark.max() > 0  # clamped to [0, 255]


def _rgb(tag: int) -> np.ndarray:
    return np.full((S, S, 3), tag % 256, dtype=np.uint8)


@pytest.mark.parametrize("depth, spacing", [(4, 3), (3, 2), (2, 1)])
def test_spaced_stacks_match_the_environments_frame_stack(depth, spacing):
    """With spacing k the stack is t, t-k, t-2k, ...; the memory rebuilds exactly what FrameStack built,
    at episode starts too, and after the ring has wrapped."""
    from tello_npe.observation import FrameStack

    replay = FrameReplay(capacity=40, frame_shape=(3, S, S), stack=depth, spacing=spacing)
    env_stack = FrameStack(depth, S, spacing)
    seen = {}
    tag = 0
    for length in (1, 4, 11, 2, 17, 9):
        seen[replay.next_pos] = env_stack.reset(_rgb(tag))
        replay.start_episode(frame(tag), np.zeros(2, np.float32))
        for k in range(length):
            tag += 1
            obs = env_stack.push(_rgb(tag))
            replay.add_step([0, 0], [0, 0], 0.0, frame(tag), np.zeros(2, np.float32), k == length - 1)
            seen[replay.next_pos - 1] = obs
        tag += 1
    held = [p for p in seen if replay.valid(np.array([p]))[0]]
    assert len(held) > 20
    for pos in held:
        assert tags(replay.stacks(np.array([pos]))[0]) == tags(seen[pos]), pos
        assert tags(replay.stacks(np.array([pos + 1]))[0]) == tags(seen[pos + 1]), pos
    # a transition whose oldest spaced frame has been overwritten is not sampled
    oldest_held = replay.next_pos - replay.capacity
    for pos in range(oldest_held, oldest_held + replay.span - 1):
        if replay.episode_start[pos % replay.capacity] < oldest_held:
            assert not replay.valid(np.array([pos]))[0]


def test_frame_stack_spacing_by_hand():
    from tello_npe.observation import FrameStack

    fs = FrameStack(depth=3, size=S, spacing=2)
    assert tags(fs.reset(_rgb(0))) == [0, 0, 0]
    for t in range(1, 6):
        out = fs.push(_rgb(t))
    assert tags(out) == [1, 3, 5]
    with pytest.raises(ValueError, match="spacing"):
        FrameStack(depth=3, size=S, spacing=0)


def test_teacher_velocities_travel_with_their_state():
    r = FrameReplay(50, (3, 4, 4), stack=2)
    r.start_episode(np.zeros((3, 4, 4), np.uint8), np.zeros(2, np.float32))
    for k in range(10):
        r.add_step([4, 2], [4, 2], 0.0, np.full((3, 4, 4), k + 1, np.uint8), np.zeros(2, np.float32), False,
                   teacher_velocity=np.array([k / 10, -k / 10], np.float32))
    b = r.sample(8, np.random.default_rng(0), need_next=False)
    # the teacher's velocity of the state at position p is what add_step got when leaving it: p
    np.testing.assert_allclose(b.teacher_velocity, np.stack([b.positions / 10, -b.positions / 10], 1), rtol=1e-6)
    assert b.next_image.size == 0 and b.obs_image.shape == (8, 6, 4, 4)
