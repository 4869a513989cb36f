"""The dataset commands: shard (frames into pairs), merge, verify, stats, preview."""
