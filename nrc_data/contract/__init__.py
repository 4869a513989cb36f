"""The on-disk data contract: fields, records, codecs, tar shards, the frame store, manifests and schemas."""
