"""The streaming loader: pair shards into training batches (workers, ranks, slabs, rays).

``make_loader`` is the entry point; ``expand_compact`` converts compact batches on the device.
Both are imported when first used, so that the package's torch-free parts (``order``: how an
epoch is drawn) can be imported without torch."""

__all__ = ["expand_compact", "make_loader"]


def __getattr__(name: str):
    if name == "make_loader":
        from .dataset import make_loader

        return make_loader
    if name == "expand_compact":
        from .slabs import expand_compact

        return expand_compact
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
