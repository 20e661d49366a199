"""Which failures are the environment's (a full disk, an I/O error, a permission) and which the
data's, so that the first are retried by the next run and never recorded as a bad segment."""

from __future__ import annotations

import errno

# OSErrors that say something about a name or a value, not about the machine.
_DATA_ERRNOS = frozenset({errno.ENAMETOOLONG, errno.EINVAL, errno.EILSEQ})


def is_environmental(exc: BaseException) -> bool:
    """Whether ``exc`` comes from the environment (ENOSPC, EIO, EACCES, EROFS, memory, a
    vanished file...) rather than from the bytes being processed: such a failure is not the
    segment's, and the next run must try it again."""
    if isinstance(exc, MemoryError):
        return True
    return isinstance(exc, OSError) and exc.errno not in _DATA_ERRNOS


def describe(exc: BaseException) -> str:
    """``Type [ERRNO]: message``, the errno's symbolic name when there is one."""
    code = getattr(exc, "errno", None)
    name = (
        f" [{errno.errorcode[code]}]" if isinstance(code, int) and code in errno.errorcode else ""
    )
    return f"{type(exc).__name__}{name}: {exc}"
