"""Each pair's ICP prior computed once per training run (``trainer.reuse_icp``, on by default).

The point-to-plane ICP (:func:`transfusionodom.model.priors.icp.projective_icp`) has no parameter and
no gradient: for a given pair of cached maps it is the same numbers at every epoch. :class:`IcpMemo`
keeps the ICP's motion and Gauss-Newton sigmas of every pair a training or validation batch has
held, keyed by (sequence, pair index), and hands them to the network as precomputed priors
(``TransFusionOdom.motion_priors`` uses them as they are) once every pair of a batch is known. A batch
with an unknown pair runs the ICP on the whole batch, as without the memo, and remembers it.

Only where a key names one input: not with ``data.augment_reverse`` or ``data.augment_mirror`` (their
windows hold the same pair indices with other maps). The memo lives in the process (each DDP rank
its own) and is not saved with checkpoints; 48 bytes a pair.
"""

from __future__ import annotations

import time

import torch

from transfusionodom.model.priors.icp import projective_icp


class IcpMemo:
    """(sequence, pair index) -> the ICP's [motion (6), sigma (6)] of that pair; ``computed`` and
    ``reused`` count the batches of each kind."""

    def __init__(self):
        self.table: dict[tuple[str, int], torch.Tensor] = {}
        self.computed = 0
        self.reused = 0
        self.seconds = 0.0        # spent running the ICP (the ``computed`` batches)

    def seconds_per_batch(self) -> float:
        """Mean seconds of one computed batch's ICP (0 before the first)."""
        return self.seconds / self.computed if self.computed else 0.0

    @staticmethod
    def applies(cfg, net) -> bool:
        """The config and network a memo is right for: an ICP prior, no augmentation that reuses keys."""
        return (bool(getattr(cfg.trainer, "reuse_icp", False)) and getattr(net, "lidar_prior", "none") != "none"
                and not cfg.data.augment_reverse and not cfg.data.augment_mirror)

    def priors(self, net, batch: dict, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{"lidar_prior": (N, 6), "lidar_prior_sigma": (N, 6)}`` of the N = B * W flattened pairs of
        ``batch`` (windows ``batch["seq"]``, ``batch["start"]``; ``inputs`` its flattened maps)."""
        W = int(batch["f2f"].shape[1])
        starts = torch.as_tensor(batch["start"]).reshape(-1).tolist()
        keys = [(str(s), int(st) + j) for s, st in zip(batch["seq"], starts) for j in range(W)]
        vertex = inputs["vertex"]
        if all(k in self.table for k in keys):
            both = torch.stack([self.table[k] for k in keys])
            self.reused += 1
        else:
            t0 = time.perf_counter()
            motion, sigma = projective_icp(vertex, inputs["normal"], *net.fov, with_sigma=True)
            self.seconds += time.perf_counter() - t0
            both = torch.cat([motion, sigma], dim=1).detach().cpu()
            self.table.update(zip(keys, both.unbind(0)))
            self.computed += 1
        both = both.to(vertex.device)
        return {"lidar_prior": both[:, :6], "lidar_prior_sigma": both[:, 6:]}
