"""Where frames come from: the procedural collector, importers of real captures, THOR, and export."""
