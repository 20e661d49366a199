"""Which SQL statements may run on the store: nothing a query does may write inside it.

Two rules, both applied to each statement as DuckDB's own parser splits and types it:

- ``check_local`` (``drivecast sql``): any statement may run, except one that could write
  inside the store. ``COPY ... TO``, ``EXPORT DATABASE`` and a writable ``ATTACH`` name their
  target as a quoted path (anything else is refused, as it cannot be checked before it runs);
  the path is resolved as DuckDB resolves it (``~``, relative to the working directory, ``..``)
  and then through symlinks, and it is refused when it lies inside the store or the store
  inside it (an ``OVERWRITE`` of a parent folder would wipe the store); COPY's
  ``FILENAME_PATTERN`` and ``FILE_EXTENSION`` may not hold a path (DuckDB follows their
  ``..``). ``EXPLAIN`` and ``PREPARE`` are checked by the statement they wrap, and
  ``import_database`` (which runs the statements of files) is refused. Settings that name
  paths (``temp_directory``, ``home_directory``, ...) are locked by the connection itself
  (feature_store.catalog.connect_local), so ``~`` and relative paths keep meaning what this
  check takes them to mean.
- ``check_sandboxed`` (queries over HTTP): only queries (SELECT, DESCRIBE, SHOW, SUMMARIZE,
  and EXPLAIN of those), none naming a function or catalog that shows the server's settings,
  paths or files (``SERVER_DETAILS``: ``current_setting``, ``duckdb_settings``, ``glob``,
  ``read_blob``, the views' definitions with the store's absolute path, ``query`` which runs
  SQL text unchecked, ...; refused as a name anywhere in the statement, quoted or not, so no
  alias or qualification reaches them), nor ``EXPLAIN ANALYZE`` (its plan names the files
  read). The sandboxed connection (``catalog.connect_sandboxed``) also turns off DuckDB's file
  access outside the store, extensions and configuration changes, so a query that gets past
  this check still cannot read ``/etc/passwd``. What stays readable: the views' rows and
  columns, the store's files by a path inside it (which the caller must already know), and
  DuckDB's catalogs of tables, columns, types and functions and its version: none of them
  holds a path or a setting.

A refused statement raises ``QueryRefused``, whose message is one line naming the statement
and why; a web layer answers it with a 400.
"""

from __future__ import annotations

import os
import re

import duckdb

_TT = duckdb.token_type
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
# ATTACH 'sqlite:file.db': a type prefix before the path (not a URL, not ':memory:').
_TYPE_PREFIX = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*:(?!//)")
# Statements a sandboxed connection runs: queries only.
_QUERY_TYPES = frozenset({duckdb.StatementType.SELECT})
_RUNS_FILES = frozenset({"import_database"})
# Names a query over HTTP may not mention, and why (module docstring).
SERVER_DETAILS = {
    "current_setting": "shows the server's settings (its paths among them)",
    "duckdb_settings": "shows the server's settings (its paths among them)",
    "glob": "lists files by path",
    "read_blob": "lists files by their absolute paths",
    "read_text": "lists files by their absolute paths",
    "parquet_metadata": "names files by their absolute paths",
    "parquet_file_metadata": "names files by their absolute paths",
    "parquet_kv_metadata": "names files by their absolute paths",
    "parquet_schema": "names files by their absolute paths",
    "parquet_bloom_probe": "names files by their absolute paths",
    "duckdb_external_file_cache": "names files by their absolute paths",
    "duckdb_temporary_files": "names files by their absolute paths",
    "duckdb_views": "shows the views' definitions, with the store's absolute path",
    "sqlite_master": "shows the views' definitions, with the store's absolute path",
    "sqlite_schema": "shows the views' definitions, with the store's absolute path",
    "sqlite_temp_master": "shows the views' definitions, with the store's absolute path",
    "sqlite_temp_schema": "shows the views' definitions, with the store's absolute path",
    "pg_views": "shows the views' definitions, with the store's absolute path",
    "duckdb_extensions": "shows where extensions are installed (the server's home folder)",
    "duckdb_secrets": "reads the server's secrets folder",
    "which_secret": "reads the server's secrets folder",
    "duckdb_logs": "may hold the server's paths",
    "duckdb_log_contexts": "may hold the server's paths",
    "query": "runs SQL text that cannot be checked first",
    "query_table": "reads tables named in text that cannot be checked first",
    "json_execute_serialized_sql": "runs SQL that cannot be checked first",
}


class QueryRefused(Exception):
    """A statement that may not run on this connection; the message is one line."""


def _short(sql: str, limit: int = 60) -> str:
    text = " ".join(sql.split()).rstrip(";")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _tokens(sql: str) -> list[tuple[str, duckdb.token_type]]:
    """(text, kind) of each token of ``sql`` by DuckDB's tokenizer, comments left out."""
    spans = duckdb.tokenize(sql)
    out = []
    for k, (start, kind) in enumerate(spans):
        end = spans[k + 1][0] if k + 1 < len(spans) else len(sql)
        if kind != _TT.comment:
            out.append((sql[start:end].strip(), kind))
    return out


def _word(token: tuple[str, duckdb.token_type]) -> str:
    text, kind = token
    return text.lower() if kind in (_TT.keyword, _TT.identifier) else ""


def _string_value(text: str) -> str | None:
    """The value of a plain string literal ('...' or $$...$$); None for any other form."""
    if len(text) >= 2 and text[0] == text[-1] == "'":
        return text[1:-1].replace("''", "'")
    m = re.fullmatch(r"\$([A-Za-z_]*)\$(.*)\$\1\$", text, re.S)
    return m.group(2) if m else None


def _at_depth_zero(tokens: list[tuple[str, duckdb.token_type]]):
    """Yield (index, token) of the tokens outside any parentheses."""
    depth = 0
    for i, tok in enumerate(tokens):
        text, kind = tok
        if kind == _TT.operator:
            depth += text.count("(") - text.count(")")
            continue
        if depth == 0:
            yield i, tok


def _local(path: str) -> str:
    return path[len("file://") :] if path.startswith("file://") else path


def _same_place(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def touches_store(path: str, store_dir: str) -> bool:
    """Whether writing ``path`` could change the store at ``store_dir``."""
    return bool(store_relation(path, store_dir))


def store_relation(path: str, store_dir: str) -> str:
    """ "inside" when ``path`` lies inside the store at ``store_dir`` (or is it), "holds" when
    the store lies inside ``path`` (a folder target that an OVERWRITE would empty), else "".

    The path is taken as a local write takes it: ``file://`` dropped, ``~`` expanded, relative
    to the working directory, ``..`` and symlinks resolved as far as it exists; a folder
    reached by another name (a bind mount) is caught by comparing each existing parent with
    the store itself. URLs (``s3://``) compare by prefix with a store at a URL.
    """
    path, store_dir = _local(path), _local(store_dir)
    path_url, store_url = bool(_URL.match(path)), bool(_URL.match(store_dir))
    if path_url or store_url:
        if not (path_url and store_url):
            return ""
        a, b = path.rstrip("/") + "/", store_dir.rstrip("/") + "/"
        return "inside" if a.startswith(b) else "holds" if b.startswith(a) else ""
    target = os.path.realpath(os.path.expanduser(path))
    store = os.path.realpath(os.path.expanduser(store_dir))
    common = os.path.commonpath([target, store])
    if common == store:
        return "inside"
    if common == target:
        return "holds"
    parent = target
    while True:
        if _same_place(parent, store):
            return "inside"
        up = os.path.dirname(parent)
        if up == parent:
            return ""
        parent = up


def _inner(tokens: list[tuple[str, duckdb.token_type]], sql: str, after: int) -> str:
    """The text of ``sql`` from token ``after`` on (the statement EXPLAIN or PREPARE wraps)."""
    spans = [s for s in duckdb.tokenize(sql) if s[1] != _TT.comment]
    return sql[spans[after][0] :] if after < len(spans) else ""


def _target_after(tokens, start: int, what: str, sql: str) -> str:
    """The quoted path that must follow token ``start``; QueryRefused when it is not one."""
    if start < len(tokens) and tokens[start][1] == _TT.string_const:
        value = _string_value(tokens[start][0])
        if value is not None:
            return value
    raise QueryRefused(
        f"refused: {what} needs its target as a quoted path (so it can be checked against "
        f"the store): {_short(sql)}"
    )


# COPY options that name files inside the target folder: DuckDB follows a '..' in them out of
# it, so they may hold no path at all.
_FILE_NAME_OPTIONS = frozenset({"filename_pattern", "file_extension"})


def _check_file_names(options: list[tuple[str, duckdb.token_type]], sql: str) -> None:
    for k, tok in enumerate(options):
        if _word(tok) not in _FILE_NAME_OPTIONS:
            continue
        value = next((t for t in options[k + 1 : k + 3] if t[1] == _TT.string_const), None)
        text = _string_value(value[0]) if value else None
        if text is None or "/" in text or "\\" in text or ".." in text:
            raise QueryRefused(
                f"refused: COPY's {tok[0].upper()} must be a plain file name (no '/' or '..'), "
                f"so that files land in the target folder: {_short(sql)}"
            )


def _write_targets(statement: duckdb.Statement) -> list[str]:
    """The paths ``statement`` would write, for the statement kinds that write files."""
    sql = statement.query
    tokens = _tokens(sql)
    kind = statement.type
    st = duckdb.StatementType
    if kind == st.COPY:
        for i, tok in _at_depth_zero(tokens):
            if i == 0:
                continue
            word = _word(tok)
            if word == "from":  # COPY table FROM 'file': reads a file into a table
                return []
            if word == "to":
                _check_file_names(tokens[i + 2 :], sql)
                return [_target_after(tokens, i + 1, "COPY ... TO", sql)]
        raise QueryRefused(f"refused: cannot tell where this COPY writes: {_short(sql)}")
    if kind == st.EXPORT:
        for i, (_, tk) in enumerate(tokens):
            if tk == _TT.string_const:
                return [_target_after(tokens, i, "EXPORT DATABASE", sql)]
        raise QueryRefused(f"refused: EXPORT DATABASE needs a quoted folder: {_short(sql)}")
    if kind == st.ATTACH:
        words = [_word(t) for t in tokens]
        read_only = "read_only" in words and not any(
            words[i] == "read_only" and i + 1 < len(words) and words[i + 1] in ("false", "0")
            for i in range(len(words))
        )
        if read_only:
            return []
        for i, (_, tk) in enumerate(tokens):
            if tk == _TT.string_const:
                path = _target_after(tokens, i, "ATTACH", sql)
                if path in ("", ":memory:") or path.startswith(":memory:"):
                    return []
                return [_TYPE_PREFIX.sub("", path, count=1)]
        raise QueryRefused(f"refused: ATTACH needs its database as a quoted path: {_short(sql)}")
    return []


def _wrapped(statement: duckdb.Statement) -> list[duckdb.Statement]:
    """The statements an EXPLAIN [ANALYZE] or a PREPARE ... AS wraps (else [])."""
    sql = statement.query
    tokens = _tokens(sql)
    st = duckdb.StatementType
    start = None
    if statement.type == st.EXPLAIN:
        start = 1
        if start < len(tokens) and _word(tokens[start]) == "analyze":
            start += 1
        if start < len(tokens) and tokens[start] == ("(", _TT.operator):  # EXPLAIN (FORMAT json)
            depth = 0
            for j in range(start, len(tokens)):
                depth += tokens[j][0].count("(") - tokens[j][0].count(")")
                if depth == 0:
                    start = j + 1
                    break
    elif statement.type == st.PREPARE:
        start = next((i + 1 for i, t in _at_depth_zero(tokens) if _word(t) == "as"), None)
    if start is None:
        return []
    return duckdb.extract_statements(_inner(tokens, sql, start))


def check_local(statement: duckdb.Statement, store_dir: str) -> None:
    """Raise ``QueryRefused`` when ``statement`` could write inside the store at ``store_dir``."""
    for inner in _wrapped(statement):
        check_local(inner, store_dir)
    if statement.type in (duckdb.StatementType.PRAGMA, duckdb.StatementType.CALL):
        if any(_word(t) in _RUNS_FILES for t in _tokens(statement.query)):
            raise QueryRefused(
                "refused: import_database runs the statements of files, which cannot be "
                f"checked against the store first: {_short(statement.query)}"
            )
    for path in _write_targets(statement):
        relation = store_relation(path, store_dir)
        if relation:
            where = "is inside" if relation == "inside" else "holds"
            raise QueryRefused(
                f"refused: {path!r} {where} the store {store_dir!r}, and no query may write "
                f"into the store (write somewhere else): {_short(statement.query)}"
            )


def _names(sql: str) -> list[str]:
    """Every name (identifier or keyword) of ``sql``, lower case, a quoted one unquoted."""
    out = []
    for text, kind in _tokens(sql):
        if kind in (_TT.keyword, _TT.identifier):
            if len(text) >= 2 and text[0] == text[-1] == '"':
                text = text[1:-1].replace('""', '"')
            out.append(text.lower())
    return out


def check_server_details(sql: str) -> None:
    """Raise ``QueryRefused`` when ``sql`` names a function or catalog of ``SERVER_DETAILS``
    (or ``information_schema.views``)."""
    names = _names(sql)
    for name in names:
        if name in SERVER_DETAILS:
            raise QueryRefused(
                f"refused: {name} {SERVER_DETAILS[name]}, which a query over HTTP may not see: "
                f"{_short(sql)}"
            )
    if "information_schema" in names and "views" in names:
        raise QueryRefused(
            "refused: information_schema.views shows the views' definitions, with the store's "
            f"absolute path, which a query over HTTP may not see: {_short(sql)}"
        )


def check_sandboxed(statement: duckdb.Statement) -> None:
    """Raise ``QueryRefused`` unless ``statement`` is a query (or an EXPLAIN of queries) that
    names none of ``SERVER_DETAILS``."""
    if statement.type == duckdb.StatementType.EXPLAIN:
        tokens = _tokens(statement.query)
        if len(tokens) > 1 and _word(tokens[1]) == "analyze":
            raise QueryRefused(
                "refused: EXPLAIN ANALYZE names the files it read (the store's absolute paths); "
                f"EXPLAIN alone shows the plan: {_short(statement.query)}"
            )
        inner = _wrapped(statement)
        if inner and all(s.type in _QUERY_TYPES for s in inner):
            check_server_details(statement.query)
            return
    elif statement.type in _QUERY_TYPES:
        check_server_details(statement.query)
        return
    words = statement.query.split(None, 1)
    kind = words[0].upper() if words else str(statement.type).rsplit(".", 1)[-1]
    raise QueryRefused(
        f"refused: only queries (SELECT, DESCRIBE, SHOW, SUMMARIZE, EXPLAIN) may run here, "
        f"not {kind}: {_short(statement.query)}"
    )
