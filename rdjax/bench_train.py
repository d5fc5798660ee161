"""Benchmarks of the train stage (placeholder until the stage lands)."""


def run():
    return []
