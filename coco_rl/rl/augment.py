"""DrQ-v2's random-shift image augmentation as a TorchRL ``Transform``.

Each image is padded by ``pad`` pixels on every side by repeating its border (replicate
padding) and cropped back to its size at an integer offset ``(dx, dy)`` drawn uniformly
from ``{0, ..., 2 * pad}`` per sample: the image moves by ``dx - pad`` columns and
``dy - pad`` rows. DrQ-v2 writes this as a bilinear ``grid_sample`` whose sampling grid
lands on pixel centres; with integer offsets that is exact indexing, which is what this
transform does (clamped row and column indices are the replicate padding), so uint8 frames
stay uint8 and no interpolation error enters.

A "sample" is everything but the last ``image_dims`` dimensions: a ``[B, 9, H, W]`` stack
of three RGB frames moves as one image (one shift for its 9 channels), as in DrQ-v2.
Every ``in_key`` draws its own shifts (DrQ-v2 augments the observation and the next
observation independently). The transform is meant for replay samples
(``transform(batch)`` or a replay buffer's ``transform=``); on an env it would shift the
observations the policy acts on, which DrQ-v2 does not do.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from coco_rl.rl import RandomShift
    >>> shift = RandomShift(pad=4, in_keys=["pixels"], seed=0)
    >>> td = TensorDict(pixels=torch.randint(0, 256, (8, 9, 64, 64), dtype=torch.uint8), batch_size=[8])
    >>> out = shift(td)
    >>> out["pixels"].shape, out["pixels"].dtype
    (torch.Size([8, 9, 64, 64]), torch.uint8)
    >>> x = torch.arange(16.).view(1, 1, 4, 4)
    >>> RandomShift.shift(x, torch.tensor([2]), torch.tensor([1]), pad=1)[0, 0]  # one column left, no row move
    tensor([[ 1.,  2.,  3.,  3.],
            [ 5.,  6.,  7.,  7.],
            [ 9., 10., 11., 11.],
            [13., 14., 15., 15.]])
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

__all__ = ["RandomShift"]


class RandomShift(Transform):
    """Random integer shifts of images with replicate padding (DrQ-v2's augmentation).

    Args:
        pad: the largest shift in pixels (DrQ-v2: 4).
        in_keys: the image entries to shift (default ``["pixels"]``).
        out_keys: where to write them (default: in place of ``in_keys``).
        image_dims: trailing dimensions that form one image (``C, H, W``: 3).
        seed: seeds the transform's own generator (``None``: a nondeterministic seed).
        device: device of the generator; shifts are moved to the data's device.
    """

    def __init__(
        self,
        pad: int = 4,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        image_dims: int = 3,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ):
        if int(pad) < 0:
            raise ValueError(f"pad must be >= 0, got {pad}")
        if int(image_dims) < 2:
            raise ValueError(f"image_dims must be >= 2 (at least H, W), got {image_dims}")
        in_keys = list(in_keys) if in_keys is not None else ["pixels"]
        super().__init__(in_keys=in_keys, out_keys=list(out_keys) if out_keys is not None else list(in_keys))
        self.pad = int(pad)
        self.image_dims = int(image_dims)
        self.generator = torch.Generator(device=device if device is not None else "cpu")
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    def set_seed(self, seed: int) -> None:
        """Restart the generator from ``seed``."""
        self.generator.manual_seed(int(seed))

    @staticmethod
    def shift(x: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor, pad: int) -> torch.Tensor:
        """``x`` ``[n, C, H, W]`` replicate-padded by ``pad`` and cropped at column ``dx[i]``,
        row ``dy[i]`` (each in ``[0, 2 * pad]``): the closed form of one draw."""
        n, _, h, w = x.shape
        dev = x.device
        rows = (dy.to(dev)[:, None] + torch.arange(h, device=dev) - pad).clamp_(0, h - 1)  # (n, H)
        cols = (dx.to(dev)[:, None] + torch.arange(w, device=dev) - pad).clamp_(0, w - 1)  # (n, W)
        batch = torch.arange(n, device=dev)[:, None, None]
        # advanced indices around a slice put their broadcast dims first: (n, H, W, C)
        return x[batch, :, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim < self.image_dims:
            raise ValueError(f"RandomShift expects [..., {', '.join('CHW'[-self.image_dims:])}] images "
                             f"({self.image_dims} trailing dims), got shape {tuple(obs.shape)}")
        lead, image = obs.shape[: obs.ndim - self.image_dims], obs.shape[obs.ndim - self.image_dims :]
        flat = obs.reshape(-1, math.prod(image[:-2]), *image[-2:])  # (samples, channels, H, W)
        n = flat.shape[0]
        if self.pad == 0 or n == 0:
            return obs.clone()
        gen_dev = self.generator.device
        dx = torch.randint(0, 2 * self.pad + 1, (n,), generator=self.generator, device=gen_dev)
        dy = torch.randint(0, 2 * self.pad + 1, (n,), generator=self.generator, device=gen_dev)
        return self.shift(flat, dx, dy, self.pad).reshape(*lead, *image)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(pad={self.pad}, in_keys={self.in_keys}, out_keys={self.out_keys})"
