"""Evaluation: planning metrics, curb and occupancy checks, reference baselines, plots and intervals; NAVSIM's PDM score (`pdms`)."""
