"""Teacher demonstrations and the large-margin loss: methods bc and d3qn-lfd (`tello-npe train --method ...`).

Both methods start the same way: the APF teacher flies every step for `bc_demo_steps` (bc) or
`lfd_demo_steps` (d3qn-lfd) environment steps, on the run's own arenas, world (randomisation, unmapped
boxes) and training layouts (episode e of `--seed S` on layout S * 100,000 + e, as every method's training
episodes), and every step goes into a replay memory that is never overwritten (`memory.FrameReplay` with
`overwrite=False`, frozen when collection ends). The last episode is cut where the count is reached (its last
transition is not terminal: TD bootstraps from it). With the same seed and count, bc and d3qn-lfd collect the
same demonstrations. What each transition holds: the teacher's discretised action (which is also the action
executed), its continuous velocity (for fuzzy imitation targets), the reward, s' and whether s' is terminal.

bc, behaviour cloning: after collection the environment is never stepped again for learning (only the greedy
validation runs fly, on the validation layouts, and nothing of them is stored) and nothing is relabelled.
Learning is supervised on that fixed set alone: alpha 0, so the loss is the imitation term of every method,
the sum over both heads of the cross-entropy of Q / imitation_temperature (as logits) against the teacher's
fuzzy memberships (imitation_targets fuzzy) or its level, on uniformly drawn minibatches (with the same
augmentation and mirror as the other methods), for `bc_updates` gradient steps or the rest of max_minutes.

d3qn-lfd, after DQfD (Hester et al., "Deep Q-learning from Demonstrations", AAAI 2018), what is built:

- the loss J = J_DQ + lfd_margin_weight * J_E + lfd_l2 * sum of the squares of every parameter of the online
  network (weights and biases), where J_DQ is the 1-step double-DQN TD term of the other methods (MSE, or
  Huber with td_loss huber, summed over both heads) on every sampled transition, and J_E the large-margin
  classification loss on the demonstrated transitions of the batch only:
  J_E = sum over heads h of mean over demo samples of [max_a (Q_h(s, a) + l(a_E,h, a)) - Q_h(s, a_E,h)],
  with l(a_E, a) = lfd_margin for a != a_E and 0 for a = a_E. The network has two action heads (forward level,
  lateral level) of five levels each, whose Q-values are separate: the margin is applied per head, to each
  head's demonstrated level, and the heads' terms are summed (as the TD and imitation terms are);
- the replay is `memory.DemoReplay`: the demonstrations partition, never overwritten, and the agent's own
  ring (buffer_size). Each minibatch draws a fixed fraction from the demonstrations, round(demo_fraction *
  batch_size), uniformly, and the rest from the agent's own transitions, uniformly; until the agent's ring
  holds batch_size transitions, all of it from the demonstrations. No prioritised replay;
- pre-training: `lfd_pretrain_updates` gradient steps on the demonstrations alone, no environment steps;
- then self-play: the agent flies epsilon-greedy (eps_start .. eps_end over eps_steps self-play steps), the
  teacher never acts (teacher_act_start and teacher_act_end must be 0) and labels nothing: the agent's own
  transitions store its own action where the teacher's would go and no velocity, and no loss term reads
  them. Every train_frequency self-play steps, gradient_steps updates of J on mixed minibatches: TD on all of
  them, the margin on the demonstrated ones. alpha is 1 (no imitation cross-entropy).

Left out of DQfD: the n-step return term (its J_n, lambda_1 = 1 there), prioritised replay (with its bonus for
demonstrations; a fixed fraction per batch instead) and its demonstrations drawn from human experts (here the
non-expert APF teacher, which also collides and stalls).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from tello_npe.learn.episodes import reset_training_episode
from tello_npe.learn.memory import FrameReplay


def large_margin_loss(q: torch.Tensor, expert: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's J_E for one head: mean over the rows of max_a (Q(s, a) + l(a_E, a)) - Q(s, a_E).

    `q` is (N, levels), `expert` (N,) the demonstrated level of each row, l(a_E, a) = `margin` for every a other
    than a_E and 0 for a_E. Zero where the demonstrated level leads every other by at least the margin; its
    gradient lowers the Q-value that wins by the margin and raises the demonstrated one. No rows: 0 (with a
    graph, so that it can be added to a loss).
    """
    if q.shape[0] == 0:
        return q.sum() * 0.0
    expert = expert.long().view(-1, 1)
    penalty = torch.full_like(q, float(margin)).scatter_(1, expert, 0.0)
    return ((q + penalty).max(dim=1).values - q.gather(1, expert).squeeze(1)).mean()


def l2_penalty(module: torch.nn.Module) -> torch.Tensor:
    """The sum of the squares of every parameter (weights and biases): DQfD's L2 term, before its weight."""
    return sum(p.pow(2).sum() for p in module.parameters())


def demonstration_capacity(steps: int, span: int) -> int:
    """Frames a never-overwritten memory needs for `steps` demonstrated steps: one per step plus one per episode
    start (at most one per step), and room for one stack."""
    return max(2 * int(steps) + 2, int(span) + 2)


def collect_demonstrations(envs: dict, arenas: list[str], seed: int, steps: int, replay: FrameReplay,
                           first_episode: int = 0, should_stop=None, on_episode=None) -> dict:
    """The teacher flies every step, episode after episode, until `steps` steps are in `replay`.

    Episode e (counted from `first_episode`) flies arena `arenas[e % len(arenas)]` on training layout
    `train_layout_seed(seed, e)`. Each step stores (s, a_teacher, a_teacher, r, s', terminated) with the
    teacher's continuous velocity of s. The episode in which the count is reached (or `should_stop()` turns
    true, checked every step) is cut there, outcome "cut". `on_episode(row)` is called after each episode with
    {"episode", "arena", "outcome", "return", "steps"}. Returns {"steps", "episodes", "successes", "complete",
    "seconds"}: steps and episodes collected, episodes the teacher reached the goal in, episodes that ended on
    their own (not cut).
    """
    t0 = time.monotonic()
    summary = {"steps": 0, "episodes": 0, "successes": 0, "complete": 0}
    episode = int(first_episode)
    while summary["steps"] < steps and not (should_stop and should_stop()):
        arena, env, obs, info = reset_training_episode(envs, arenas, seed, episode)
        replay.start_episode(np.ascontiguousarray(obs["image"][-3:]), obs["goal"])
        teacher = np.asarray(info["teacher_action"], dtype=np.int64)
        velocity = info.get("teacher_velocity")
        ret, n, outcome = 0.0, 0, "cut"
        while True:
            obs, reward, terminated, truncated, info = env.step(teacher.copy())
            replay.add_step(teacher, teacher, reward, np.ascontiguousarray(obs["image"][-3:]), obs["goal"],
                            terminated, velocity)
            teacher = np.asarray(info["teacher_action"], dtype=np.int64)
            velocity = info.get("teacher_velocity")
            ret += float(reward)
            n += 1
            summary["steps"] += 1
            if terminated or truncated:
                outcome = info.get("outcome") or ("timeout" if truncated else "unknown")
                summary["complete"] += 1
                summary["successes"] += outcome == "success"
                break
            if summary["steps"] >= steps or (should_stop and should_stop()):
                break
        summary["episodes"] += 1
        if on_episode:
            on_episode({"episode": episode, "arena": arena, "outcome": outcome, "return": ret, "steps": n})
        episode += 1
    summary["seconds"] = round(time.monotonic() - t0, 2)
    summary["teacher_success"] = (round(summary["successes"] / summary["complete"], 4) if summary["complete"]
                                  else None)
    return summary
