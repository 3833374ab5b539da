"""Evaluation: scripted command suites, play loops and metrics of trained policies."""
