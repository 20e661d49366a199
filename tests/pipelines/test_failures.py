"""Which failures are the environment's (retried) and which the data's (recorded)."""

from __future__ import annotations

import errno

import pytest

from pipelines.failures import describe, is_environmental


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EIO, errno.EACCES, errno.EROFS, errno.ENOENT])
def test_io_failures_are_environmental(code):
    assert is_environmental(OSError(code, "x"))
    assert is_environmental(MemoryError())


@pytest.mark.parametrize("exc", [OSError(errno.ENAMETOOLONG, "x"), ValueError("x"), KeyError("k")])
def test_data_failures_are_not(exc):
    assert not is_environmental(exc)


def test_describe_names_the_errno():
    assert describe(OSError(errno.ENOSPC, "No space left on device")) == (
        "OSError [ENOSPC]: [Errno 28] No space left on device"
    )
    assert describe(ValueError("bad")) == "ValueError: bad"
