"""
One deterministic episode of a saved model as an animated GIF, labelled with its return, seed and env steps.

    # a run's final model, saved by `reproduce.py run --save-model DIR`
    python benchmarks/render_agent.py DIR/speq__Hopper-v5__0.zip --env Hopper-v5 --out docs/img/speq_hopper.gif

MuJoCo renders without a display through EGL (``MUJOCO_GL=egl``, set here unless already set), through the
env's tracking camera where it has one. Frames are taken every ``--every`` env steps and shrunk to ``--width``
pixels, so that a 1,000-step Hopper-v5 episode stays under 2 MB (1.86 MB at the defaults), and play at the
env's own speed unless ``--fps`` is given.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from harness.cli import parse_overrides
from PIL import Image, ImageDraw
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_speq.presets import ENGINES


def load_any(path: Path) -> BaseAlgorithm:
    """The saved model at ``path``, whichever of the harness's engines (SPEQ, SB3 SAC, CrossQ) saved it."""
    errors = []
    for engine in ENGINES.values():
        try:
            return engine.load(path, device="cpu")
        except (ValueError, KeyError, TypeError) as error:  # another engine's file: its policy class differs
            errors.append(f"{engine.__name__}: {error}")
    raise SystemExit(f"{path}: not a model of {', '.join(e.__name__ for e in ENGINES.values())} ({'; '.join(errors)})")


def render_env(env_id: str, camera: str, env_kwargs: dict) -> gym.Env:
    """
    The env rendering to arrays through its camera ``camera`` where its model has one (MuJoCo's "track"
    follows the body), else through Gymnasium's default view, which stays where the episode starts.
    """
    probe = gym.make(env_id, **env_kwargs)
    model = getattr(probe.unwrapped, "model", None)
    names = [model.camera(i).name for i in range(model.ncam)] if model is not None else []
    probe.close()
    kwargs: dict[str, Any] = {"camera_name": camera} if camera in names else {}
    return gym.make(env_id, render_mode="rgb_array", **kwargs, **env_kwargs)


def episode_frames(
    model: BaseAlgorithm, env_id: str, seed: int, every: int, width: int, max_steps: int, env_kwargs: dict, camera: str
) -> tuple[list[Image.Image], float, int, float]:
    """The frames of one deterministic episode (every ``every`` steps), its return, its length and the env's step (s)."""
    env = render_env(env_id, camera, env_kwargs)
    dt = float(getattr(env.unwrapped, "dt", 0.04))
    obs, _ = env.reset(seed=seed)
    frames: list[Image.Image] = []
    total, steps, done = 0.0, 0, False
    while not done and steps < max_steps:
        if steps % every == 0:
            frame = Image.fromarray(np.asarray(env.render()))
            frames.append(frame.resize((width, round(frame.height * width / frame.width))))
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        total, steps, done = total + float(reward), steps + 1, terminated or truncated
    env.close()
    return frames, total, steps, dt


def label(frames: list[Image.Image], text: str) -> list[Image.Image]:
    """``text`` written into the top left corner of every frame, dark on a light band."""
    out = []
    for frame in frames:
        frame = frame.convert("RGB")
        draw = ImageDraw.Draw(frame)
        box = draw.multiline_textbbox((4, 4), text)
        draw.rectangle((0, 0, box[2] + 4, box[3] + 4), fill=(245, 245, 245))
        draw.multiline_text((4, 4), text, fill=(20, 20, 20))
        out.append(frame)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="a saved model (.zip)")
    parser.add_argument("--env", required=True, help="the env id it was trained on")
    parser.add_argument("--out", type=Path, required=True, help="the GIF to write")
    parser.add_argument("--seed", type=int, default=0, help="the episode's reset seed")
    parser.add_argument("--every", type=int, default=8, help="keep one frame every this many env steps")
    parser.add_argument("--width", type=int, default=224, help="frame width in pixels")
    parser.add_argument("--max-steps", type=int, default=1_000)
    parser.add_argument("--fps", type=int, default=None, help="frames per second (default: the env's own speed)")
    parser.add_argument(
        "--camera", default="track", help="the env's camera to film through, where it has one (track: follows the body)"
    )
    parser.add_argument("--title", default=None, help="the label's first words (default: the model's file name)")
    parser.add_argument(
        "--env-set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="gym.make arguments, as reproduce.py run --env-set takes them",
    )
    args = parser.parse_args()
    for flag in ("every", "width", "max_steps", "fps"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be at least 1, got {getattr(args, flag)}")
    if not args.model.is_file():
        parser.error(f"model: no file {args.model}")
    env_kwargs = parse_overrides(args.env_set, "--env-set")  # as reproduce.py run reads them
    model = load_any(args.model)
    episode = (args.seed, args.every, args.width, args.max_steps, env_kwargs, args.camera)
    frames, total, steps, dt = episode_frames(model, args.env, *episode)
    title = args.title or args.model.stem
    text = (
        f"{title}\nreturn {total:,.0f} in {steps} steps (episode seed {args.seed})\ntrained {model.num_timesteps:,} env steps"
    )
    frames = label(frames, text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    frame_ms = round(1000 / args.fps) if args.fps is not None else max(round(1000 * dt * args.every), 20)
    frames[0].save(args.out, save_all=True, append_images=frames[1:], duration=frame_ms, loop=0, optimize=True)
    size = args.out.stat().st_size
    print(f"{text.replace(chr(10), '; ')}; {len(frames)} frames, {size / 1e6:.2f} MB -> {args.out}")


if __name__ == "__main__":
    main()
