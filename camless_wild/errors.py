"""Errors a user can cause. Each message says what is wrong and what to do about it."""


class CamlessError(Exception):
    """Base class: the CLI prints the message on one line and exits with status 2."""


class ConfigError(CamlessError):
    """An invalid option, configuration file or combination of options."""


class WeightsError(CamlessError):
    """Pretrained weights or a checkpoint that cannot be obtained or do not fit the model."""


class DataError(CamlessError):
    """Input data (videos, shards, datasets, split lists) that is missing or unusable."""


class OutputError(CamlessError):
    """An output that cannot be written: a full disk, a file size limit, a folder without write permission."""


class SourceError(CamlessError):
    """One ingest source failed; `status` is one of the manifest statuses."""

    def __init__(self, status: str, message: str):
        super().__init__(message)
        self.status = status
