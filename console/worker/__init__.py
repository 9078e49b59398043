"""The procedure worker (no viser here): requests in, events out, one background thread."""

from . import events, requests
from .procedure_log import ProcedureLog, read_log
from .states import GUIDED_STEPS, State, refusal_reason
from .worker import Procedure, ProcedureWorker, RequestError, WorkerContext

__all__ = [
    "GUIDED_STEPS",
    "Procedure",
    "ProcedureLog",
    "ProcedureWorker",
    "RequestError",
    "State",
    "WorkerContext",
    "events",
    "read_log",
    "refusal_reason",
    "requests",
]
