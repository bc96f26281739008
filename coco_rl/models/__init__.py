"""World-model components: tokenizer, transformer, the world model and its checkpoints."""

from .blocks import KVCache
from .checkpoint import CheckpointError, load_checkpoint, load_weights, save_checkpoint
from .tokenizer import TokenizerConfig, VideoTokenizer
from .token_transformer import TokenTransformer
from .transformer import TransformerConfig, WorldTransformer, make_transformer
from .world_model import CoCoWorldModel, WorldModelConfig

__all__ = [
    "CheckpointError",
    "CoCoWorldModel",
    "KVCache",
    "TokenTransformer",
    "TokenizerConfig",
    "TransformerConfig",
    "VideoTokenizer",
    "WorldModelConfig",
    "WorldTransformer",
    "load_checkpoint",
    "load_weights",
    "make_transformer",
    "save_checkpoint",
]
