"""Offline jobs below the command line: batch prediction, benchmarking, evaluation runs and
the benchmark study. cli/ parses flags and calls them; nothing here imports the web service."""
