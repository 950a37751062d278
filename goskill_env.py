"""MetaWorld for every stage: the paper's task sets, one env per task, and where each episode starts.

Collection (collect_sac.py), evaluation (evaluate.py) and fine-tuning (finetune_ml45.py) all make their envs
and draw their start positions here, so a data episode and an evaluation episode run on the same kind of env
and differ only in their seed stream (`task_seed(..., stream)`). metaworld is imported only when an env is
made: the training stages import this file for the task names alone. The rendering of evaluated episodes
(`evaluate.py --capture-video`: `check_rendering`, `VideoRecorder`) lives at the end.
"""

from __future__ import annotations

import os
import zlib

import numpy as np

from goskill_utils import N_GOALS, GoSkillError, atomic_write

# Paper appendix A, Table "Detailed task set" (v2 names; v3 below); MT10 is MetaWorld's own.
MT10 = (
    "reach push pick-place door-open drawer-open drawer-close button-press-topdown peg-insert-side "
    "window-open window-close "
).split()
MT30 = (
    "basketball bin-picking button-press-topdown button-press button-press-wall coffee-button "
    "coffee-pull coffee-push dial-turn disassemble door-close door-lock door-open door-unlock "
    "drawer-close drawer-open faucet-close faucet-open hand-insert handle-press-side handle-press "
    "handle-pull-side handle-pull lever-pull peg-insert-side pick-out-of-hole pick-place-wall "
    "push-back push reach "
).split()
ML45_TEST = "bin-picking box-close door-lock door-unlock hand-insert".split()
MT50 = (
    "assembly basketball bin-picking box-close button-press-topdown button-press-topdown-wall "
    "button-press button-press-wall coffee-button coffee-pull coffee-push dial-turn disassemble "
    "door-close door-lock door-open door-unlock hand-insert drawer-close drawer-open faucet-open "
    "faucet-close hammer handle-press-side handle-press handle-pull-side handle-pull lever-pull "
    "pick-place-wall pick-out-of-hole pick-place plate-slide plate-slide-side plate-slide-back "
    "plate-slide-back-side peg-insert-side peg-unplug-side soccer stick-push stick-pull push "
    "push-wall push-back reach reach-wall shelf-place sweep-into sweep window-open window-close "
).split()
TASK_SETS = {
    "mt10": MT10,
    "mt30": MT30,
    "mt50": MT50,
    "ml45-train": [t for t in MT50 if t not in ML45_TEST],
    "ml45-test": ML45_TEST,
}
TASK_SETS = {k: [f"{t}-v3" for t in v] for k, v in TASK_SETS.items()}


def resolve_tasks(spec: str) -> list[str]:
    """`mt10` or `reach-v3,push` -> list of v3 task names. Unknown names raise GoSkillError."""
    if spec.lower() in TASK_SETS:
        return list(TASK_SETS[spec.lower()])
    names = [s.strip() for s in spec.split(",") if s.strip()]
    names = [n if n.endswith("-v3") else f"{n}-v3" for n in names]
    unknown = [n for n in names if n not in TASK_SETS["mt50"]]
    if unknown or not names:
        raise GoSkillError(
            f"--tasks: unknown task {', '.join(unknown) or repr(spec)}; valid: named sets "
            f"{', '.join(TASK_SETS)} or task names {', '.join(TASK_SETS['mt50'])}"
        )
    return list(dict.fromkeys(names))


def make_task_env(task: str, benchmark_seed: int, render_size: int | None = None):
    """One goal-observable MetaWorld env for `task` and its 50 goals (`env.set_task(goals[g])`).

    `metaworld.MT1(task, seed=benchmark_seed)` draws the same 50 goals for a task whatever other
    tasks a run uses (an `MT50(seed=...)` would draw them in sequence over all 50 tasks). Used by
    every stage, including the evaluation of ML45's held-out tasks (goal-observable envs, as for every task).
    render_size: the env also renders `render_size`^2 RGB frames from the "corner" camera (`render_frame`).
    """
    import metaworld

    benchmark = metaworld.MT1(task, seed=benchmark_seed)
    kw = {} if render_size is None else dict(render_mode="rgb_array", width=render_size, height=render_size)
    env = benchmark.train_classes[task](**kw, **({"camera_name": "corner"} if render_size else {}))
    return env, list(benchmark.train_tasks)


def render_frame(env) -> np.ndarray:
    """An RGB frame [size, size, 3] uint8 of an env made with `render_size`; rendering only reads the simulator
    state, so an episode's numbers are the same with and without it (tested). MetaWorld's named cameras render
    upside down: flipped here. Several envs render in turn, each with its own OpenGL context, so the env's own
    context is made current first (gymnasium does this only for an env with several viewers)."""
    viewer = env.mujoco_renderer._viewers.get("rgb_array")
    if viewer is not None:
        viewer.make_context_current()
    return np.ascontiguousarray(np.flipud(env.render()))


def task_seed(seed: int, task: str, stream: str = "data") -> int:
    """A per-task seed that does not depend on the task's position in --tasks.

    `stream` separates the seed streams: "data" (collection) and "eval" (evaluate.py) hash to
    different seeds, so evaluation positions are fresh draws, not the data's.
    """
    salt = task if stream == "data" else f"{stream}/{task}"
    return (seed * 1_000_003 + zlib.crc32(salt.encode())) % (2**31)


class GoalSampler:
    """Where each episode of one env starts: the random-goal setting, or MetaWorld's 50 fixed goals.

    random (paper, appendix A: "both objects and goals are reset randomly at the start of each
    episode"; official release: `_freeze_rand_vec = False`): after `set_task`, every `reset()` draws a
    fresh position from the env's own RNG, seeded once with `seed`. fixed: episode e on goal e mod 50.
    `reset(env)` -> (obs, rand_vec), rand_vec being the position the episode runs on (3-6 floats).
    """

    def __init__(self, env, goals: list, mode: str, seed: int):
        if mode not in ("random", "fixed"):
            raise GoSkillError(f"--goals: expected random or fixed, found {mode!r}")
        self.env, self.goals, self.mode, self.episode = env, goals, mode, 0
        env.set_task(goals[0])
        env.seed(seed)
        if mode == "random":
            env._freeze_rand_vec = False
            env.seeded_rand_vec = True

    def goal_index(self) -> int:
        """The fixed goal of the next episode, or -1 (random)."""
        return self.episode % N_GOALS if self.mode == "fixed" else -1

    def reset(self):
        if self.mode == "fixed":
            self.env.set_task(self.goals[self.episode % N_GOALS])
        self.episode += 1
        obs, _ = self.env.reset()
        return obs, np.array(self.env._last_rand_vec, dtype=np.float64)


def replay_reset(env, goals: list, rand_vec: np.ndarray):
    """Reset `env` onto a stored episode's position (its `rand_vec`): stepping the stored actions from
    here reproduces the episode (observations to ~1e-8, rewards to ~1e-7)."""
    env.set_task(goals[0])
    env._last_rand_vec = np.array(rand_vec, dtype=np.float64).copy()
    env._freeze_rand_vec = True
    return env.reset()[0]


# ----------------------------------------------------------------------------------------------
# Videos (evaluate.py --capture-video): the evaluated episodes themselves, rendered while they run
# ----------------------------------------------------------------------------------------------
def check_rendering() -> None:
    """MuJoCo needs an OpenGL backend to render; headless, EGL is tried unless MUJOCO_GL says otherwise."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    try:
        env, goals = make_task_env("reach-v3", 0, render_size=16)
        env.set_task(goals[0])
        env.reset()
        render_frame(env)
        env.close()
    except Exception as e:
        first = (str(e).splitlines() or [""])[0][:100]
        raise GoSkillError(
            f"--capture-video: MuJoCo cannot render with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
            f"({type(e).__name__}: {first}); headless machines: install libosmesa6 (apt-get install libosmesa6) "
            f"and set MUJOCO_GL=osmesa, or MUJOCO_GL=egl with an EGL driver"
        ) from None


class VideoRecorder:
    """Frames of the first `episodes` evaluation episodes of each task, taken every `every` steps from the same
    envs that are evaluated (rendering only reads the simulator state). Each frame: a band with the task, step,
    active skill and return so far, and a border in the skill's colour, so a change of skill shows at a glance."""

    def __init__(self, out_dir: str, episodes: int, size: int, every: int):
        import matplotlib

        self.dir, self.episodes, self.size, self.every = os.path.join(out_dir, "videos"), episodes, size, every
        self.colors = [tuple(int(255 * c) for c in matplotlib.colormaps["tab20"](i)[:3]) for i in range(20)]
        self.frames: dict[tuple[str, int], list] = {}

    def capture(self, step: int, skills, envs: list[tuple], ret, success) -> None:
        """A frame of every recorded env at this step: envs = (task, episode, env) per live env, in the order of
        the wave's `ret` / `success` and of the agent's acting skills `skills` [N] (None: no skills)."""
        for j, (task, episode, env) in enumerate(envs):
            if episode < self.episodes:
                s_j = None if skills is None else int(skills[j])
                self.add(task, episode, env, step, skill=s_j, ret=ret[j], success=success[j])

    def add(self, task: str, episode: int, env, step: int, skill: int | None, ret: float, success: bool) -> None:
        from PIL import Image, ImageDraw

        img = Image.fromarray(render_frame(env))
        draw = ImageDraw.Draw(img)
        color = (128, 128, 128) if skill is None else self.colors[skill % 20]
        b = max(3, self.size // 40)
        draw.rectangle([0, 0, self.size - 1, self.size - 1], outline=color, width=b)
        text = f"{task.removesuffix('-v3')} t={step}" + ("" if skill is None else f" skill {skill}")
        draw.rectangle([b, b, self.size - b, b + 24], fill=(0, 0, 0))
        draw.text((b + 3, b + 1), text, fill=(255, 255, 255))
        draw.text((b + 3, b + 12), f"return {ret:.0f}" + ("  success" if success else ""), fill=(255, 255, 255))
        self.frames.setdefault((task, episode), []).append(img)

    def write(self) -> list[str]:
        """One video per recorded episode and an 8-frame strip (PNG), each written atomically."""
        import importlib.util

        from PIL import Image

        os.makedirs(self.dir, exist_ok=True)
        paths = []
        mp4 = importlib.util.find_spec("imageio_ffmpeg") is not None
        for (task, ep), frames in self.frames.items():
            base = os.path.join(self.dir, f"{task}__episode{ep}")
            if mp4:
                import imageio.v2 as imageio

                arrays = [np.asarray(x) for x in frames]
                atomic_write(base + ".mp4", lambda f, a=arrays: imageio.mimwrite(f, a, format="mp4", fps=20))
                paths.append(base + ".mp4")
            else:
                gif = dict(format="GIF", save_all=True, append_images=frames[1:], duration=50, loop=0)
                atomic_write(base + ".gif", lambda f, first=frames[0], kw=gif: first.save(f, **kw))
                paths.append(base + ".gif")
            pick = np.linspace(0, len(frames) - 1, min(8, len(frames))).round().astype(int)
            strip = Image.new("RGB", (self.size * len(pick), self.size))
            for i, k in enumerate(pick):
                strip.paste(frames[k], (i * self.size, 0))
            atomic_write(base + "_strip.png", lambda f, im=strip: im.save(f, format="PNG"))
            paths.append(base + "_strip.png")
        return paths
