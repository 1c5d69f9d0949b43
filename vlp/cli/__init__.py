"""The vlp commands (train, evaluate, experiment, export-bank, demo); cli.py dispatches to these modules."""
