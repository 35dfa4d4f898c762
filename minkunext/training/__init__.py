"""Training: Truncated Smooth-AP, the pair batch sampler, augmentation, multistaged steps, the
trainer, configs and distributed helpers."""
from .losses import TruncatedSmoothAP
from .multistage import multistaged_step, single_pass_step
from .sampler import PairBatchSampler, batch_masks

__all__ = ["TruncatedSmoothAP", "PairBatchSampler", "batch_masks", "multistaged_step",
           "single_pass_step"]
