"""The Python client of IRC Lab Service (docs/client.md): `from app.client import Client`.

It needs only httpx (tqdm for the progress bar, pandas for `beliefs`, each imported when used) and
imports nothing else of the service, so it runs on a lab's laptop; pyproject's import contracts
keep it that way. The `irc upload`, `irc fit-remote`, `irc result` and `irc report` commands are
app/client/commands.py.
"""

from app.client.client import DEFAULT_URL, Client
from app.client.errors import ClientError, FitFailed, NotReady, ProblemError, ServerUnreachable, WaitTimeout
from app.client.progress import FitBar
from app.client.results import (
    Comparison,
    CrossValidation,
    Dataset,
    Fit,
    FitGroup,
    FitResult,
    GroupFit,
    Recovery,
    SideBySide,
)

__all__ = [
    "DEFAULT_URL",
    "Client",
    "ClientError",
    "Comparison",
    "CrossValidation",
    "Dataset",
    "Fit",
    "FitBar",
    "FitFailed",
    "FitGroup",
    "FitResult",
    "GroupFit",
    "NotReady",
    "ProblemError",
    "Recovery",
    "ServerUnreachable",
    "SideBySide",
    "WaitTimeout",
]
