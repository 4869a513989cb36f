"""One importer per capture format, each reading a source into checked frames."""
