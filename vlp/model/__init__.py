"""The driving model and its inputs: config and presets, camera-to-BEV model, depth, datasets, image cache, precision."""
