"""Versioned JSON Schemas of the data contract (records and manifests) and the Arrow schemas
of the Parquet indexes. Files only; ``nrc_data.schemas`` loads them and validates."""
