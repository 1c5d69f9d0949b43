"""The core: what a host planner needs (losses, text bank, BEV grid and masks, contracts); imports nothing of ours outside vlp/core."""
