"""World-model components: tokenizer, transformer, the world model and its checkpoints."""

from .blocks import KVCache
from .checkpoint import CheckpointError, load_checkpoint, load_weights, save_checkpoint
from .tokenizer import TokenizerConfig, VideoTokenizer
from .transformer import TransformerConfig, WorldTransformer
from .world_model import CoCoWorldModel, WorldModelConfig

__all__ = [
    "CheckpointError",
    "CoCoWorldModel",
    "KVCache",
    "TokenizerConfig",
    "TransformerConfig",
    "VideoTokenizer",
    "WorldModelConfig",
    "WorldTransformer",
    "load_checkpoint",
    "load_weights",
    "save_checkpoint",
]
