"""Front ends that drive castex from other applications (no torch imports here)."""
