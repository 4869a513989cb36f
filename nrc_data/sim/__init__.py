"""The embedded procedural indoor-room simulator: floor plans, furniture, a box ray caster."""
