"""The paper's experiments, run over several seeds."""
