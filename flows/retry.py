"""Which failures are worth retrying: transient infrastructure faults, not bad input."""

from __future__ import annotations

from typing import Any

from distributed import KilledWorker
from distributed.comm.core import CommClosedError
from prefect.tasks import exponential_backoff

TRANSIENT = (OSError, KilledWorker, CommClosedError, TimeoutError, ConnectionError)


def is_transient_error(error: BaseException | None) -> bool:
    """I/O errors, a lost worker, a dropped connection, CUDA out of memory."""
    if error is None:
        return False
    if isinstance(error, TRANSIENT):
        return True
    return type(error).__name__ == "OutOfMemoryError"  # torch.cuda.OutOfMemoryError


def transient_retries(backoff_factor: float, retries: int = 2) -> dict[str, Any]:
    """A task's retry options: ``retries`` more tries with exponential backoff, for transient
    faults only."""
    return {
        "retries": retries,
        "retry_delay_seconds": exponential_backoff(backoff_factor=backoff_factor),
        "retry_condition_fn": is_transient,
    }


def is_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Prefect ``retry_condition_fn``: retry a failed task only for a transient fault."""
    try:
        state.result()
    except BaseException as error:  # the task's own exception is re-raised here
        return is_transient_error(error)
    return False
