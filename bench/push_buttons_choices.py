"""Which button does a push_buttons checkpoint head for, before and after each press?

Success on push_buttons needs three things at once: the order read from the prompt, each colour found in the image,
and a memory of which buttons are done. This teases them apart. Along expert episodes of seeds no demo and no
evaluation suite uses (7000 on; ``--first-seed 0``: the demos' own), every ``--every`` steps the policy is asked for
a chunk (its memory sees the episode as under the sync scheme); the button nearest the chunk's last xy target is its
choice, the button the task asks next is the answer, scored by how many presses are done. The expert's own action
``--every - 1`` steps on is scored the same way: the metric's ceiling (below 1 where the expert is still leaving the
last button). Chance is 1/3 before the first press; a policy that remembers nothing is at chance after it too.
``--forget`` resets the policy before every chunk (a MemoryVLA without its memory): what the memory adds is the
difference. How near: the median xy distance (m) of the chunk's last target, and of the expert's action, from the
answer's centre, beside the median distance between an episode's two nearest buttons (a target nearer a neighbour
than that half-spacing presses it instead).

``--closed-loop``: the policy's own chunks are executed (the sync scheme, as ``dostwins eval`` runs it) instead of
the expert's actions, and every chunk is scored at once against the button the task asks next: where the choices go
wrong in the states the policy's own motion reaches (no expert column then). In both, ``first_chunk_right`` counts the
episodes whose first chunk (asked at the start, before any motion, the same in both) heads for the right button, and
``first_press_right`` those whose first press was the right button.

``--probe N``: instead, linear probes (logistic regression) of the hidden state the policy's LLM hands on at an
episode's first step, fitted on N demo seeds and scored on the ``--episodes`` held-out ones: whether it carries the
first colour the prompt names, the scene's colours (the first button's), and which button has the first colour.

    python bench/push_buttons_choices.py CHECKPOINT [--episodes 30] [--forget] [--closed-loop] [--json out.json]
    python bench/push_buttons_choices.py CHECKPOINT --probe 240 --episodes 100
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dexvla.data.imagesize import ImageSize
from dexvla.policies.runtime import Policy
from dexvla_client.types import Observation
from dostwins.env import TwinEnv
from dostwins.tasks.expert import world_to_base

FIRST_SEED = 7000  # the demos use 0.., the evaluation suites 100000..


def nearest(buttons: dict[str, np.ndarray], xy: np.ndarray) -> str:
    return min(buttons, key=lambda c: float(np.linalg.norm(xy - buttons[c])))


def twin(policy: Policy, size: int) -> TwinEnv:
    """The push_buttons twin rendering the policy's cameras at ``size`` x ``size`` (as trained), ee_abs control."""
    return TwinEnv("push_buttons", controller="ee_abs", views=tuple(policy.cameras),
                   image_size=ImageSize(height=size, width=size))


def choices(policy: Policy, episodes: int, every: int, size: int, forget: bool = False,
            closed_loop: bool = False, first_seed: int = FIRST_SEED) -> dict:
    env = twin(policy, size)
    tally = {done: {"asked": 0, "policy": 0, "expert": 0, "policy_m": [], "expert_m": []} for done in range(3)}
    spacing: list[float] = []  # per episode, the distance between its two nearest buttons
    first_right = first_chunk = 0
    for seed in range(first_seed, first_seed + episodes):
        obs = env.reset(seed=seed)
        policy.reset()
        expert, task = env.expert(), env.task
        due: list[tuple[int, int, str, np.ndarray]] = []  # (step scored at, presses done, answer, policy's xy)
        chunk = None
        for t in range(task.horizon):
            done = len(task.presses)
            if done >= 3:
                break
            buttons = {task.color_of[b]: world_to_base(env, env.data.xpos[env.scene.objects[b].body])[:2]
                       for b in task.BUTTONS}
            if t % every == 0:
                if forget:
                    policy.reset()
                chunk = np.asarray(policy.act(Observation(obs["images"], obs["state"], env.prompt, step=t)).actions)
                if t == 0:
                    first_chunk += nearest(buttons, chunk[-1, :2]) == task.order[0]
                # along the expert's path scored beside the expert's action every - 1 steps on; closed loop at once
                due.append((t + (0 if closed_loop else every - 1), done, task.order[done], chunk[-1, :2]))
            if t == 0:
                xy = list(buttons.values())
                spacing.append(min(float(np.linalg.norm(a - b)) for i, a in enumerate(xy) for b in xy[i + 1:]))
            action = chunk[min(t % every, len(chunk) - 1)] if closed_loop else expert.act(env)
            for item in [d for d in due if d[0] == t]:
                _, at, answer, target = item
                tally[at]["asked"] += 1
                tally[at]["policy"] += nearest(buttons, target) == answer
                tally[at]["policy_m"].append(float(np.linalg.norm(target - buttons[answer])))
                if not closed_loop:
                    tally[at]["expert"] += nearest(buttons, action[:2]) == answer
                    tally[at]["expert_m"].append(float(np.linalg.norm(action[:2] - buttons[answer])))
                due.remove(item)
            obs, *_ = env.step(action)
        first_right += bool(task.presses) and task.presses[0] == task.order[0]
        print(f"episode {seed - first_seed + 1}/{episodes}", file=sys.stderr, end="\r")
    by = {str(done): {"asked": v["asked"], "policy_right": v["policy"] / max(v["asked"], 1),
                      "expert_right": None if closed_loop else v["expert"] / max(v["asked"], 1),
                      "policy_to_answer_m": _median(v["policy_m"]), "expert_to_answer_m": _median(v["expert_m"])}
          for done, v in tally.items()}
    return {"by_presses_done": by, "button_spacing_m": _median(spacing), "first_chunk_right": first_chunk,
            "first_press_right": first_right}


def probe(policy: Policy, train: int, test_seeds: range, size: int) -> dict:
    """Linear probes of what the policy's LLM hands on at an episode's first step (its last position's hidden state:
    MemoryVLA's and CogACT's cognition token before the readout, OFT's last action slot): fitted on the demos' seeds
    0..``train - 1``, scored there and on ``test_seeds``; targets the first colour the prompt names (the language),
    the colour of the scene's first button (the layout, seen in the image) and which button has the first colour
    named (the two bound). (train, test) accuracy each, chance 1/3.
    """
    import torch

    env = twin(policy, size)
    grab: dict[str, np.ndarray] = {}

    def hook(_mod: object, _inp: object, out: object) -> None:
        h = out[0] if isinstance(out, tuple) else out
        grab["h"] = h[:, -1].detach().float().cpu().numpy()

    handle = policy.model.vlm.register_forward_hook(hook)
    try:
        def features(seeds: range) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            x, colour, button, layout = [], [], [], []
            for seed in seeds:
                obs = env.reset(seed=seed)
                policy.reset()
                task = env.task
                policy.act(Observation(obs["images"], obs["state"], env.prompt, step=0))
                x.append(grab["h"][0])
                colour.append(sorted(task.color_of.values()).index(task.order[0]))
                button.append(list(task.BUTTONS).index({c: b for b, c in task.color_of.items()}[task.order[0]]))
                layout.append(sorted(task.color_of.values()).index(task.color_of[task.BUTTONS[0]]))
            return np.stack(x), np.asarray(colour), np.asarray(button), np.asarray(layout)

        xa, ca, ba, la = features(range(train))
        xb, cb, bb, lb = features(test_seeds)
    finally:
        handle.remove()
    mu, sd = xa.mean(0), xa.std(0) + 1e-6
    xa_t, xb_t = (torch.tensor((x - mu) / sd, dtype=torch.float32) for x in (xa, xb))

    def fit(ya: np.ndarray, yb: np.ndarray) -> list[float]:  # L2-regularised multinomial logistic regression
        w = torch.zeros(xa_t.shape[1], 3, requires_grad=True)
        b = torch.zeros(3, requires_grad=True)
        opt = torch.optim.LBFGS([w, b], max_iter=500)
        target = torch.as_tensor(ya)

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(xa_t @ w + b, target) + 1e-3 * (w * w).sum()
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            return [float(((x @ w + b).argmax(1).numpy() == y).mean()) for x, y in ((xa_t, ya), (xb_t, yb))]

    return {"train_episodes": train, "test_episodes": len(test_seeds), "first_colour": fit(ca, cb),
            "layout": fit(la, lb), "first_button": fit(ba, bb)}


def _median(x: list[float]) -> float | None:
    return float(np.median(x)) if x else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path, help="a push_buttons checkpoint (its cameras are rendered)")
    p.add_argument("--episodes", type=int, default=30, help="expert episodes (default: 30)")
    p.add_argument("--every", type=int, default=8, help="steps between the policy's chunks (default: 8)")
    p.add_argument("--size", type=int, default=96, help="image side in pixels, as trained (default: 96)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--forget", action="store_true", help="reset the policy before every chunk (no memory)")
    p.add_argument("--closed-loop", action="store_true",
                   help="execute the policy's chunks instead of the expert's actions (choices in its own states)")
    p.add_argument("--first-seed", type=int, default=FIRST_SEED,
                   help=f"seed of the first episode (default: {FIRST_SEED}, used by no demo or suite; 0: the demos' "
                        "own seeds, what the policy was trained on)")
    p.add_argument("--probe", type=int, default=0, metavar="N",
                   help="instead of the choices: linear probes of the policy's LLM output at the first step, fitted on "
                        "the demos' seeds 0..N-1 and scored on the --episodes seeds from --first-seed: does it know "
                        "the first colour named, the colour of the first button, and the button that has the first "
                        "colour? (N >= 10; default: 0, no probe)")
    p.add_argument("--json", type=Path, help="also write the result here")
    args = p.parse_args(argv)
    if args.probe and args.probe < 10:
        p.error(f"--probe N fits on N >= 10 demo seeds, got {args.probe}")
    if args.first_seed < 0:
        p.error(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.episodes < 1 or args.every < 1:
        p.error(f"--episodes and --every must be >= 1, got {args.episodes} and {args.every}")
    policy = Policy.from_checkpoint(args.checkpoint, device=args.device)
    if args.probe:
        seeds = range(args.first_seed, args.first_seed + args.episodes)
        out = {"checkpoint": str(args.checkpoint), "probe": probe(policy, args.probe, seeds, args.size)}
    else:
        out = {"checkpoint": str(args.checkpoint), "episodes": args.episodes, "every": args.every,
               "first_seed": args.first_seed, "forget": args.forget, "closed_loop": args.closed_loop,
               **choices(policy, args.episodes, args.every, args.size, args.forget, args.closed_loop,
                         args.first_seed)}
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
