"""The streaming loader: pair shards into training batches (workers, ranks, slabs, rays).

``make_loader`` is the entry point; ``expand_compact`` converts compact batches on the device."""

from .dataset import make_loader
from .slabs import expand_compact

__all__ = ["expand_compact", "make_loader"]
