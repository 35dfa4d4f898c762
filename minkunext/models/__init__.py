"""Networks (MinkUNeXt, its ablation path, MinkLoc3D / MinkLoc3Dv2), blocks, GeM, registry and
checkpoint loading."""
from .blocks import BasicBlock, BottleneckBlock, ECABasicBlock, ECALayer, MinkNeXtBlock, make_block
from .checkpoint import CheckpointError, load_pretrained, save_checkpoint
from .gem import GeM
from .minkfpn import MinkFPN
from .minkunext import MinkUNeXt
from .registry import create_model, list_models, model_config, model_entry

__all__ = [
    "MinkUNeXt", "MinkFPN", "MinkNeXtBlock", "BasicBlock", "BottleneckBlock", "ECABasicBlock",
    "ECALayer", "make_block", "GeM", "create_model", "list_models", "model_config", "model_entry",
    "load_pretrained", "save_checkpoint", "CheckpointError",
]
