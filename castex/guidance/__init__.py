"""Guidance plugins: SDS in x0 form with DeepFloyd IF, tiny test models, and the closed-form reference model.

Heavy imports (diffusers, transformers) happen in the submodules, on use.
"""

from .base import Guidance, GuidanceOutput, PromptEmbeddings, cache_root, to_model_space

__all__ = ["Guidance", "GuidanceOutput", "PromptEmbeddings", "cache_root", "to_model_space"]
