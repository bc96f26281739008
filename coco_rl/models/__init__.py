"""World-model components: tokenizer, transformer, the world model and its checkpoints."""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .tokenizer import TokenizerConfig, VideoTokenizer
from .transformer import KVCache, TransformerConfig, WorldTransformer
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
    "save_checkpoint",
]
