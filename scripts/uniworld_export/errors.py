"""The exporter's one error type: every message names the log, token, file or field."""


class ExportError(Exception):
    """Bad or missing input; the message says which and what was expected."""


class SkipScene(ExportError):
    """This scene cannot be exported (the reason is counted in the summary); others go on."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
