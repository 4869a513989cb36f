"""nrc_data: posed multi-view frame datasets (collect, shard, load) for NRC."""
