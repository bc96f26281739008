"""MetaWorld (v3) with pixel observations as a TorchRL env, and MetaWorld's scripted experts.

:class:`MetaWorldPixelEnv` runs one MetaWorld task (``"button-press-topdown-wall"``, ...)
and renders a camera into ``pixels`` in the data contract; :class:`MetaWorldExpertPolicy`
is the task's scripted policy from ``metaworld.policies`` (optionally with Gaussian
action noise) as a TorchRL policy. Needs the ``metaworld`` extra
(``pip install "coco_rl[metaworld]"``: metaworld 3.x and the mujoco it pins); this module
imports without it and raises ``ImportError`` on use.

Output of a step (``batch_size=[]``):

===========================  ==========================  ==================================================
key                          shape / dtype               meaning
===========================  ==========================  ==================================================
``pixels``                   ``[3, H, W]`` uint8          the camera frame (``[K, 3, H, W]``, oldest first,
                                                          with ``frame_stack=K > 1``)
``state``                    ``[39]`` float32             MetaWorld's observation: hand xyz, gripper opening,
                                                          object poses, the same for the previous step, and
                                                          the goal xyz (observable: last 3 entries)
``action``                   ``[4]`` float32 in [-1, 1]   hand ``dx, dy, dz`` and gripper effort
``reward``                   ``[1]`` float32              MetaWorld's (v2 reward function, 0 to 10)
``success``                  ``[1]`` bool                 MetaWorld's ``info["success"]`` after the step
``done`` / ``terminated`` /  ``[1]`` bool                 ``max_steps`` steps truncate the episode;
``truncated``                                             terminated only with ``terminate_on_success``
===========================  ==========================  ==================================================

Rendering. Frames are rendered offscreen (no window) through MuJoCo's OpenGL backend named
by ``MUJOCO_GL``, which defaults to ``egl`` (``os.environ.setdefault`` when this module is
imported) and is read when an env is built, so it works even though torchrl imports
mujoco early. Fallbacks: ``MUJOCO_GL=osmesa`` (pure software, needs libOSMesa; slower)
on a headless machine, ``MUJOCO_GL=glfw`` with a display. A failing backend raises
``RuntimeError`` saying so. EGL on a machine without a GPU is Mesa's software rasteriser
(llvmpipe): about 10 frames/s at MuJoCo's default quality at 64x64 on one core, so the env
renders into a 64x64-sized offscreen buffer with no shadows, no multisampling and no
reflections (``shadows=True`` / ``multisample=4`` bring the first two back; reflections
change a handful of pixels). Measured speeds are in ``docs/data.md``.

Orientation. MetaWorld's cameras were designed for mujoco-py, which returned OpenGL's
bottom-up rows, so ``mujoco.Renderer`` (and MetaWorld's own ``render()``) shows the
``corner`` cameras upside down (:meth:`MetaWorldPixelEnv.render_raw`). ``flip="vertical"``
(the default) reverses the rows, which gives the classic MetaWorld frames (table at the
bottom, robot on the left). Those frames are a mirror image of the scene (the camera's
handedness is lost, e.g. a counter-clockwise turn looks clockwise);
``flip="rotate180"`` is the true camera image (robot on the right) and ``flip="none"``
the raw render. The ``corner`` camera's image x axis is the world direction
``(-1, 1, 0)``: a horizontal image mirror swaps the action's ``dx`` and ``dy``.

Seeding. ``seed`` (or ``env.set_seed(s)``) seeds MetaWorld's ``np_random``, from which
every reset draws the task's random object and goal positions, so
``env.set_seed(s); env.reset()`` gives the same start every time; MuJoCo itself is
deterministic. The goal is observable in ``state`` (MetaWorld's ``MT1`` setting, not the
goal-hidden ``ML1`` one) because the scripted experts read it.

Examples:
    >>> import pytest; _ = pytest.importorskip("metaworld")
    >>> from torchrl.envs.utils import check_env_specs
    >>> from coco_rl.envs import MetaWorldPixelEnv, MetaWorldExpertPolicy
    >>> env = MetaWorldPixelEnv("button-press-topdown-wall", seed=0, max_steps=4)
    >>> check_env_specs(env, seed=0)
    >>> td = env.rollout(10, MetaWorldExpertPolicy(env.task, noise=0.1, seed=0))
    >>> td["pixels"].shape, td["next", "success"].shape, bool(td["next", "truncated"][-1])
    (torch.Size([4, 3, 64, 64]), torch.Size([4, 1]), True)
    >>> env.close()
"""

from __future__ import annotations

import atexit
import collections
import os
import warnings
import weakref
from typing import Literal, Sequence

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (lazily, below)

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["MetaWorldPixelEnv", "MetaWorldExpertPolicy", "check_exploration", "metaworld_task_names", "STATE_DIM", "ACTION_DIM"]

STATE_DIM = 39
ACTION_DIM = 4
_FLIPS = ("vertical", "rotate180", "none")
_INSTALL = 'MetaWorld is not installed: pip install "coco_rl[metaworld]" (metaworld>=3, mujoco)'

_live_renderers: "weakref.WeakSet" = weakref.WeakSet()
_atexit_registered = False


def _import_metaworld():
    try:
        import mujoco
        import metaworld  # noqa: F401  (registers the envs)
        from metaworld import env_dict, policies
    except ImportError as e:
        raise ImportError(f"{_INSTALL} ({e})") from e
    return mujoco, env_dict, policies


def _close_live_renderers():
    # runs before mujoco's atexit eglTerminate (atexit is LIFO and this is registered after
    # the GL backend is imported), so renderers still alive at exit free their contexts cleanly
    for r in list(_live_renderers):
        try:
            r.close()
        except Exception:
            pass


def _gl_context_class():
    """The GL context class for the *current* ``MUJOCO_GL``. mujoco picks its backend once,
    when first imported (torchrl imports it early), so this looks it up again."""
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend in ("disable", "disabled", "off", "false", "0"):
        raise RuntimeError(f"rendering is disabled (MUJOCO_GL={backend!r}); set MUJOCO_GL=egl, osmesa or glfw")
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:  # glfw (needs a display), glx, or unset
        from mujoco.glfw import GLContext
    return GLContext


def _context_releaser(ctx):
    """A function that unbinds ``ctx`` from the calling thread (EGL), or a no-op.

    An EGL context can be current in one thread only: left bound to the thread that built
    the env, it cannot be made current by another (``EGL_BAD_ACCESS``), which is what
    happens when a Ray actor builds the env in one thread and steps it in another. So the
    renderer unbinds its context after every use (one EGL call per frame)."""
    if not type(ctx).__module__.startswith("mujoco.egl"):
        return lambda: None
    from mujoco import egl

    def release():
        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_CONTEXT)

    return release


class _OffscreenRenderer:
    """The minimum of ``mujoco.Renderer``: one fixed camera into an ``[H, W, 3]`` uint8 buffer
    in OpenGL's row order (bottom row first), with its own GL context."""

    def __init__(self, mujoco, model, camera_id: int, height: int, width: int):
        global _atexit_registered
        self._mujoco = mujoco
        self._model = model
        self._ctx = None
        self._con = None
        self._ctx = _gl_context_class()(width, height)
        if not _atexit_registered:
            atexit.register(_close_live_renderers)
            _atexit_registered = True
        _live_renderers.add(self)
        self._ctx.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self.scene = mujoco.MjvScene(model, maxgeom=1000)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = camera_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._buf = np.empty((height, width, 3), dtype=np.uint8)
        self._release = _context_releaser(self._ctx)
        self._release()

    def render(self, data) -> np.ndarray:
        """The frame (a view of an internal buffer, bottom row first)."""
        m = self._mujoco
        if self._con is None:
            raise RuntimeError("render called after close")
        self._ctx.make_current()
        try:
            m.mjv_updateScene(self._model, data, self.option, None, self.camera, m.mjtCatBit.mjCAT_ALL, self.scene)
            m.mjr_render(self._rect, self.scene, self._con)
            m.mjr_readPixels(self._buf, None, self._rect, self._con)
        finally:
            self._release()
        return self._buf

    def close(self) -> None:
        # the MjrContext's GL objects must be freed in *its* GL context: freeing them while
        # another renderer's context is current deletes that renderer's buffers instead
        # (mujoco.Renderer.close frees the GL context first and so has that problem)
        if self._con is not None:
            if self._ctx is not None:
                self._ctx.make_current()
            self._con.free()
            self._con = None
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def _env_name(task: str) -> str:
    task = task.strip()
    for suffix in ("-goal-observable", "-goal-hidden"):
        if task.endswith(suffix):
            task = task[: -len(suffix)]
    return task if task.endswith(("-v3", "-v2")) else f"{task}-v3"


def metaworld_task_names() -> list[str]:
    """The MetaWorld v3 task names (without the ``-v3`` suffix) that have a scripted expert."""
    _, env_dict, policies = _import_metaworld()
    names = [n for n in env_dict.ALL_V3_ENVIRONMENTS if n in policies.ENV_POLICY_MAP]
    return sorted(n[: -len("-v3")] for n in names)


def _task_class(task: str):
    _, env_dict, _ = _import_metaworld()
    name = _env_name(task)
    if name not in env_dict.ALL_V3_ENVIRONMENTS:
        known = ", ".join(sorted(n[:-3] for n in env_dict.ALL_V3_ENVIRONMENTS))
        raise ValueError(f"unknown MetaWorld task {task!r}; v3 tasks are: {known}")
    return name, env_dict.ALL_V3_ENVIRONMENTS[name]


def _check_settings(*, image_size: int, frame_stack: int, max_steps: int, action_repeat: int, flip: str) -> None:
    """Positive sizes and counts, and a known ``flip``."""
    for name, value in (("image_size", image_size), ("frame_stack", frame_stack), ("max_steps", max_steps),
                        ("action_repeat", action_repeat)):
        if int(value) < 1:
            raise ValueError(f"{name} must be positive, got {value}")
    if flip not in _FLIPS:
        raise ValueError(f"flip must be one of {_FLIPS}, got {flip!r}")


def _goal_observable_task(cls, max_path_length: int):
    """The plain task class, configured as MetaWorld's goal-observable (MT1) variant, but
    drawing the random positions of every reset from its own seeded ``np_random``."""
    env = cls(render_mode=None)
    env._partially_observable = False
    env.__dict__.pop("sawyer_observation_space", None)  # cached; depends on observability
    env.observation_space = env.sawyer_observation_space
    env._set_task_called = True
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.max_path_length = max_path_length
    return env


def _open_renderer(mujoco, model, camera: str, image_size: int, shadows: bool, multisample: int) -> _OffscreenRenderer:
    """An offscreen renderer of ``camera``: a buffer of the image size, no reflections, and
    unless asked for no shadows and no MSAA (fast offscreen rendering)."""
    try:
        model.camera(camera)
    except KeyError:
        names = [model.camera(i).name for i in range(model.ncam)]
        raise ValueError(f"unknown camera {camera!r}; the scene has {names}") from None
    model.vis.global_.offwidth = image_size
    model.vis.global_.offheight = image_size
    if not shadows:
        model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = int(multisample)
    try:
        renderer = _OffscreenRenderer(mujoco, model, model.camera(camera).id, image_size, image_size)
    except Exception as e:  # no usable OpenGL backend
        gl = os.environ.get("MUJOCO_GL", "")
        raise RuntimeError(
            f"MuJoCo could not create an offscreen OpenGL context (MUJOCO_GL={gl!r}): {e!r}. "
            "Headless: install EGL (libegl1) or OSMesa (libosmesa6) and set MUJOCO_GL=egl or "
            "MUJOCO_GL=osmesa; with a display use MUJOCO_GL=glfw."
        ) from e
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    return renderer


class MetaWorldPixelEnv(EnvBase):
    """One MetaWorld v3 task with rendered ``pixels`` (and ``state``) in the data contract.

    Args:
        task: MetaWorld task name, with or without ``-v3`` (``"button-press-topdown-wall"``).
        seed: seeds the random object / goal positions of the resets (``None``: random).
        image_size: frame height and width in pixels.
        frame_stack: ``K > 1`` gives ``pixels`` ``[K, 3, H, W]`` (the last ``K`` frames,
            oldest first; the reset frame is repeated at the start of an episode).
        max_steps: steps per episode (agent steps, each ``action_repeat`` simulator steps);
            the last one is ``truncated``.
        action_repeat: simulator steps per env step, all under the same action: the rewards
            are summed, ``success`` is true if any of them succeeded, and only the last
            simulator state is rendered (rendering costs about 30x the physics in software
            GL, so a repeat of 2 nearly doubles the frames per second over
            ``FrameSkipTransform``, which renders every simulator step).
        camera: a camera of the MetaWorld scene (``corner``, ``corner2``, ``corner3``,
            ``corner4``, ``topview``, ``behindGripper``, ``gripperPOV``).
        flip: ``"vertical"`` (classic MetaWorld frames, upright), ``"rotate180"`` (the true,
            unmirrored camera image) or ``"none"`` (MuJoCo's raw render); see the module doc.
        state: include MetaWorld's 39-d ``state`` observation (the experts need it).
        terminate_on_success: end the episode (``terminated``) at the first success.
        shadows, multisample: rendering quality (off by default: 5-10x faster in software).
        device: where the output tensors live.
    """

    def __init__(
        self,
        task: str = "button-press-topdown-wall",
        *,
        seed: int | None = None,
        image_size: int = 64,
        frame_stack: int = 1,
        max_steps: int = 100,
        action_repeat: int = 1,
        camera: str = "corner",
        flip: Literal["vertical", "rotate180", "none"] = "vertical",
        state: bool = True,
        terminate_on_success: bool = False,
        shadows: bool = False,
        multisample: int = 0,
        device=None,
    ):
        mujoco, _, _ = _import_metaworld()
        _check_settings(image_size=image_size, frame_stack=frame_stack, max_steps=max_steps,
                        action_repeat=action_repeat, flip=flip)
        super().__init__(device=device, batch_size=torch.Size([]))
        self.env_name, cls = _task_class(task)
        self.task = self.env_name[: -len("-v3")]
        self.image_size = int(image_size)
        self.frame_stack = int(frame_stack)
        self.max_steps = int(max_steps)
        self.action_repeat = int(action_repeat)
        self.camera = camera
        self.flip = flip
        self.include_state = bool(state)
        self.terminate_on_success = bool(terminate_on_success)
        self._mw = _goal_observable_task(cls, self.max_steps * self.action_repeat)
        self._renderer = _open_renderer(mujoco, self._mw.model, camera, self.image_size, shadows, multisample)
        self._frames: collections.deque = collections.deque(maxlen=self.frame_stack)
        self._obs: np.ndarray | None = None
        self._steps = 0
        self._declare_specs()
        if seed is not None:
            self.set_seed(seed)
        self.is_closed = False

    def _declare_specs(self) -> None:
        """The observation, action, reward and done specs of the data contract."""
        h = w = self.image_size
        shape = (3, h, w) if self.frame_stack == 1 else (self.frame_stack, 3, h, w)
        obs = {"pixels": Bounded(0, 255, shape, dtype=torch.uint8, device=self.device),
               "success": Categorical(2, (1,), dtype=torch.bool, device=self.device)}
        if self.include_state:
            obs["state"] = Unbounded((STATE_DIM,), dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(obs, shape=())
        self.action_spec = Bounded(-1.0, 1.0, (ACTION_DIM,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded((1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, (1,), dtype=torch.bool, device=self.device),
            shape=(),
        )

    # -- rendering ---------------------------------------------------------------------
    def render_raw(self) -> np.ndarray:
        """The current frame as ``mujoco.Renderer`` (and MetaWorld's ``render()``) gives it:
        ``[H, W, 3]`` uint8, no flip (upside down for the ``corner`` cameras)."""
        return np.ascontiguousarray(self._renderer.render(self._mw.data)[::-1])

    def render(self) -> np.ndarray:
        """The current frame as the env outputs it: ``[H, W, 3]`` uint8, oriented per ``flip``."""
        gl = self._renderer.render(self._mw.data)  # OpenGL rows: bottom first = render_raw() flipped
        if self.flip == "vertical":
            img = gl
        elif self.flip == "rotate180":
            img = gl[:, ::-1]
        else:
            img = gl[::-1]
        return np.array(img)  # a copy: the buffer is reused

    def _frame(self) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(self.render().transpose(2, 0, 1)))

    def _pixels(self) -> torch.Tensor:
        if self.frame_stack == 1:
            return self._frames[-1].to(self.device)
        return torch.stack(list(self._frames)).to(self.device)

    def _out(self, reward: float | None, success: bool, terminated: bool, truncated: bool) -> TensorDict:
        dev = self.device
        term = torch.tensor([terminated], device=dev)
        trunc = torch.tensor([truncated], device=dev)
        out = {"pixels": self._pixels(), "success": torch.tensor([success], device=dev),
               "done": term | trunc, "terminated": term, "truncated": trunc}
        if reward is not None:
            out["reward"] = torch.tensor([reward], dtype=torch.float32, device=dev)
        if self.include_state:
            out["state"] = torch.as_tensor(self._obs, dtype=torch.float32, device=dev)
        return TensorDict(out, batch_size=[])

    # -- EnvBase -----------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        obs, _ = self._mw.reset()
        self._obs = obs
        self._steps = 0
        frame = self._frame()
        self._frames.clear()
        for _ in range(self.frame_stack):
            self._frames.append(frame)
        return self._out(None, False, False, False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        a = action.detach().to("cpu", torch.float64).numpy().reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"MetaWorld actions are [{ACTION_DIM}] (dx, dy, dz, gripper), got {tuple(action.shape)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action holds NaN or inf values: {a.tolist()}")
        if np.abs(a).max() > 1.0 + 1e-6:
            raise ValueError(
                f"action {np.round(a, 4).tolist()} is outside [-1, 1] (MetaWorld would clip it silently); "
                "clip it yourself (e.g. action.clamp(-1, 1)) if that is what you want"
            )
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        reward, success = 0.0, False
        for _ in range(self.action_repeat):
            obs, r, _, _, info = self._mw.step(a)
            reward += float(r)
            success = success or bool(info.get("success", 0.0))
        self._obs = obs
        self._steps += 1
        self._frames.append(self._frame())
        terminated = self.terminate_on_success and success
        truncated = self._steps >= self.max_steps and not terminated
        return self._out(reward, success, terminated, truncated)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        self._mw.seed(int(seed) % (2**63))

    def close(self, *, raise_if_closed: bool = True) -> None:
        renderer = self.__dict__.get("_renderer")
        if renderer is not None:
            try:
                renderer.close()
            except Exception:
                pass
            self._renderer = None
        mw = self.__dict__.get("_mw")
        if mw is not None:
            try:
                mw.close()
            except Exception:
                pass
        self.is_closed = True

    def __repr__(self) -> str:
        return (f"MetaWorldPixelEnv(task={self.task!r}, image_size={self.image_size}, camera={self.camera!r}, "
                f"flip={self.flip!r}, frame_stack={self.frame_stack}, max_steps={self.max_steps}, "
                f"action_repeat={self.action_repeat})")


def check_exploration(explore: float, explore_hold: int = 1, explore_scale: float = 1.0) -> None:
    """Raise ``ValueError`` naming the first of :class:`MetaWorldExpertPolicy`'s exploration
    options out of range (``explore`` in [0, 1], ``explore_hold`` a whole number >= 1,
    ``explore_scale`` in (0, 1])."""
    if not 0.0 <= explore <= 1.0:
        raise ValueError(f"explore is a probability in [0, 1], got {explore}")
    if int(explore_hold) != explore_hold or explore_hold < 1:
        raise ValueError(f"explore_hold is a whole number of steps >= 1, got {explore_hold}")
    if not 0.0 < explore_scale <= 1.0:
        raise ValueError(f"explore_scale must lie in (0, 1], got {explore_scale}")


class MetaWorldExpertPolicy(TensorDictModuleBase):
    """MetaWorld's scripted expert for a task as a TorchRL policy: reads ``state``, writes
    ``action``.

    The expert's action is clipped to [-1, 1] (what MetaWorld would execute), Gaussian noise
    of std ``noise`` is added and the result clipped to [-1, 1] again; that is the action
    written (and so the one the env applies and a rollout records). With ``explore > 0``,
    each step independently takes instead, with that probability, an action drawn uniformly
    from [-1, 1]^4: an expert-only collection makes the action nearly a function of the
    state (the bias of the paper), and these steps break that link while the expert's
    steps still carry the episode through the task. ``explore_hold`` keeps each exploratory
    action for that many steps (temporally correlated exploration, as the hand follows its
    target with a lag), and ``explore_scale`` shrinks its ``dx, dy, dz`` (the gripper keeps
    its full range).

    Args:
        task: MetaWorld task name (with or without ``-v3``).
        noise: std of the Gaussian action noise (0: the deterministic expert).
        seed: seed of the noise generator (``reseed`` sets it again, e.g. per episode).
        explore: probability per step of a uniform random action instead of the expert's.
        explore_hold: steps each exploratory action is kept (1: a new draw every step).
        explore_scale: factor on the exploratory ``dx, dy, dz`` (in (0, 1]).

    Examples:
        >>> import pytest; _ = pytest.importorskip("metaworld")
        >>> import numpy as np
        >>> from coco_rl.envs import MetaWorldExpertPolicy
        >>> policy = MetaWorldExpertPolicy("reach", noise=0.0, seed=0, explore=1.0)
        >>> a = policy.act(np.zeros(39))
        >>> a.shape, a.dtype, bool((np.abs(a) <= 1).all())
        ((4,), dtype('float32'), True)
    """

    def __init__(self, task: str, noise: float = 0.0, seed: int | Sequence[int] | None = None,
                 explore: float = 0.0, explore_hold: int = 1, explore_scale: float = 1.0):
        super().__init__()
        _, _, policies = _import_metaworld()
        name = _env_name(task)
        if name not in policies.ENV_POLICY_MAP:
            raise ValueError(f"MetaWorld has no scripted policy for {task!r}")
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        check_exploration(explore, explore_hold, explore_scale)
        self.task = name[: -len("-v3")]
        self.expert = policies.ENV_POLICY_MAP[name]()
        self.noise = float(noise)
        self.explore = float(explore)
        self.explore_hold = int(explore_hold)
        self.explore_scale = float(explore_scale)
        self.in_keys = ["state"]
        self.out_keys = ["action"]
        self.reseed(seed)

    def reseed(self, seed: int | Sequence[int] | None) -> None:
        """Restart the noise generator from ``seed`` (and drop a held exploratory action)."""
        self.rng = np.random.default_rng(seed)
        self._held, self._hold_left = None, 0

    def act(self, state: np.ndarray) -> np.ndarray:
        """The action ``[4]`` float32 for one MetaWorld observation ``[39]``."""
        with warnings.catch_warnings():  # the experts' gains trip MetaWorld's "may be too high" warning
            warnings.simplefilter("ignore")
            a = np.asarray(self.expert.get_action(np.asarray(state, dtype=np.float64)), dtype=np.float64)
        a = np.clip(a, -1.0, 1.0)
        if self._hold_left > 0:
            self._hold_left -= 1
            return self._held.copy()
        # no draw at explore=0: expert-only collections keep the noise stream they always had
        if self.explore > 0 and self.rng.random() < self.explore:
            e = self.rng.uniform(-1.0, 1.0, size=a.shape).astype(np.float32)
            e[:3] *= np.float32(self.explore_scale)
            self._held, self._hold_left = e, self.explore_hold - 1
            return e.copy()
        if self.noise > 0:
            a = np.clip(a + self.rng.normal(0.0, self.noise, size=a.shape), -1.0, 1.0)
        return a.astype(np.float32)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get("state", None)
        if state is None:
            raise KeyError("MetaWorldExpertPolicy reads 'state': build the env with state=True")
        s = state.detach().to("cpu", torch.float64).numpy()
        flat = s.reshape(-1, s.shape[-1])
        actions = np.stack([self.act(row) for row in flat]).reshape(*s.shape[:-1], ACTION_DIM)
        tensordict.set("action", torch.as_tensor(actions, device=state.device))
        return tensordict
