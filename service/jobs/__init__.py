"""Encoding jobs: the runner interface and the local process-based runner."""

from service.jobs.runner import JobRunner, LocalProcessRunner

__all__ = ["JobRunner", "LocalProcessRunner"]
