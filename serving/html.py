"""The browser view's HTML: Jinja2 templates (serving/templates/), every value autoescaped.

Static assets are the package's own (serving/static/) and plotly's offline bundle
(``plotly/package_data/plotly.min.js``), so the pages load nothing from outside the server.
"""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlencode

import jinja2
from fastapi.responses import HTMLResponse

from feature_store.sql_format import display_value

TEMPLATES = Path(__file__).parent / "templates"
STATIC = Path(__file__).parent / "static"
MAX_CELL = 120  # characters of one value shown in an HTML table


def plotly_js() -> Path:
    """plotly's offline bundle, as its Python package ships it."""
    import plotly

    return Path(plotly.__file__).parent / "package_data" / "plotly.min.js"


def _number(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def cell(value: Any) -> str:
    """A query result's value as short text (as ``drivecast sql`` shows it in a table)."""
    return display_value(value, MAX_CELL)[0]


def sql_href(query: str) -> str:
    """The link of the SQL page running ``query``."""
    return "/sql?" + urlencode({"q": query})


@cache
def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters["number"] = _number
    env.filters["cell"] = cell
    env.filters["pathpart"] = lambda s: quote(str(s), safe="")
    env.filters["sqlstr"] = lambda s: "'" + str(s).replace("'", "''") + "'"
    env.globals["sql_href"] = sql_href
    return env


def page(template: str, status_code: int = 200, **context: Any) -> HTMLResponse:
    """``template`` rendered with ``context`` as an HTML response."""
    html = environment().get_template(template).render(**context)
    return HTMLResponse(html, status_code=status_code)


def error_page(status_code: int, message: str) -> HTMLResponse:
    """A page saying what was wrong, with ``status_code``."""
    return page("error.html", status_code, title=f"{status_code}", message=message)
