"""BEV models behind one protocol: presets, plug-ins, worker mode."""
