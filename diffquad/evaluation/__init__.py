"""Evaluation: closed loop, trials, experiments (evaluate, when2fail, delay margin), metrics, results, plots."""
