"""Keeping API keys out of the logs.

Browsers cannot set headers on a WebSocket, so the viewer and other web clients send
their key as the query parameter ``?key=KEY`` (``auth``), and uvicorn's access log
writes every request's path with its query. :func:`install_redaction` makes every log
record of the process (uvicorn's, the ``websockets`` library's, ours) go out with the
values of ``key=`` query parameters, ``Authorization`` and ``X-API-Key`` values replaced
by ``***``, whatever handler or formatter writes it: the redaction is done when the
record is made (``logging.setLogRecordFactory``), on its message and each of its
arguments (and its traceback), so formatters that read the arguments themselves
(uvicorn's access log formatter) see the redacted ones.
"""

from __future__ import annotations

import logging
import re
from typing import Any

#: ``key=VALUE`` in a query string (also ``api_key=``, ``access_key=``), and the
#: credentials of an ``Authorization`` or ``X-API-Key`` header written as text.
_PATTERNS = (
    (re.compile(r"((?:^|[?&;\s\"'])(?:[a-z_]*key)=)[^&;\s\"'#]*", re.IGNORECASE), r"\1***"),
    (
        re.compile(
            r"(authorization['\"]?\s*[:=]\s*['\"]?(?:bearer|basic)\s+)[^\s'\",]+", re.IGNORECASE
        ),
        r"\1***",
    ),
    (re.compile(r"(x-api-key['\"]?\s*[:=]\s*['\"]?)[^\s'\",]+", re.IGNORECASE), r"\1***"),
)
REDACTED = "***"


def redact(text: str) -> str:
    """``text`` with key values replaced by ``***`` (see the module docstring)."""
    if "key" not in text.lower() and "authorization" not in text.lower():
        return text  # the common case, no regex
    for pattern, repl in _PATTERNS:
        text = pattern.sub(repl, text)
    return text


def _redact_arg(v: Any) -> Any:
    if isinstance(v, str):
        return redact(v)
    if isinstance(v, bytes):
        return redact(v.decode("latin-1")).encode("latin-1")
    return v


_installed = False
_formatter = logging.Formatter()


def install_redaction() -> None:
    """Redact every log record made from now on in this process (idempotent)."""
    global _installed
    if _installed:
        return
    _installed = True
    make = logging.getLogRecordFactory()

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = make(*args, **kwargs)
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redact_arg(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redact_arg(v) for k, v in record.args.items()}
        if record.exc_info and record.exc_info[0] is not None and not record.exc_text:
            # formatters use exc_text when it is set: the traceback, redacted
            record.exc_text = redact(_formatter.formatException(record.exc_info))
        return record

    logging.setLogRecordFactory(factory)
