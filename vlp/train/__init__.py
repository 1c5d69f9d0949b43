"""Training the driving model: the loop, its monitor, and inference over a split."""
