"""TAIL adapters: kinds (LoRA, prefix, bottleneck, RoboAdapter), one injection and batching
mechanism, and the adapter file format."""
from adapters.adapter_set import AdapterSet, adapter_tensor_shapes
from adapters.config import TAIL_KINDS, AdapterConfig
from adapters.weights import AdapterWeights, stack_adapters

__all__ = ["AdapterConfig", "AdapterSet", "AdapterWeights", "TAIL_KINDS", "adapter_tensor_shapes", "stack_adapters"]
