"""Benchmarks of the data stage (placeholder until the stage lands)."""


def run():
    return []
