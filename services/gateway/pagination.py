"""Cursor/limit pagination of the gateway's lists: a page of at most `limit` items and, when
more follow, a `Link: <path?limit=N&cursor=C>; rel="next"` header (RFC 8288; the body stays
the plain list). The cursor is opaque to clients: the obj_id of the last instrument listed, or
the Redis stream id of the last job entry examined."""

from __future__ import annotations

import re
from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import HTTPException, Query, Response

_STREAM_ID = re.compile(r"^\d{1,20}-\d{1,20}$")
#: the `limit` query parameter of the instrument and rig lists
PageLimit = Annotated[int, Query(ge=1, le=1000, description="at most this many")]
_CURSOR_DOC = "the next page's cursor (Link header)"
#: the `cursor` query parameters of the instrument and rig lists (an obj_id, a rig id)
InstrumentCursor = Annotated[str | None, Query(max_length=16, description=_CURSOR_DOC)]
RigCursor = Annotated[str | None, Query(max_length=20, description=_CURSOR_DOC)]


def with_link(response: Response, page: tuple[list[dict[str, Any]], str | None]) -> list[Any]:
    """The items of `page` (`instruments_page`, `rigs_page`), its `Link` set on `response`."""
    items, link = page
    if link is not None:
        response.headers["Link"] = link
    return items


def next_link(path: str, limit: int, cursor: str) -> str:
    """The `Link` header value of the page after `cursor`."""
    return f'<{path}?{urlencode({"limit": limit, "cursor": cursor})}>; rel="next"'


def _bad_cursor(message: str) -> HTTPException:
    return HTTPException(422, detail={"field": "cursor", "message": message})


def instruments_page(
    metas: list[dict[str, Any]], limit: int, cursor: str | None, path: str
) -> tuple[list[dict[str, Any]], str | None]:
    """(the instruments after `cursor`, sorted by obj_id, at most `limit`; the next page's
    `Link` or None). An instrument registered meanwhile with a higher obj_id shows up on a
    later page; one deleted meanwhile does not shift the pages."""
    after = 0
    if cursor is not None:
        if not cursor.isdigit():
            raise _bad_cursor("not a cursor of this list (use the Link header's)")
        after = int(cursor)
    rest = sorted((m for m in metas if int(m["obj_id"]) > after), key=lambda m: int(m["obj_id"]))
    page = rest[:limit]
    link = next_link(path, limit, str(page[-1]["obj_id"])) if len(rest) > limit else None
    return page, link


def rigs_page(
    recs: list[dict[str, Any]], limit: int, cursor: str | None, path: str
) -> tuple[list[dict[str, Any]], str | None]:
    """(the rigs after `cursor` (a checked rig id), sorted by id, at most `limit`; the next
    page's `Link` or None)."""
    ordered = sorted(recs, key=lambda r: str(r["id"]))
    rest = [r for r in ordered if cursor is None or str(r["id"]) > cursor]
    page = rest[:limit]
    link = next_link(path, limit, str(page[-1]["id"])) if len(rest) > limit else None
    return page, link


def check_stream_cursor(cursor: str | None) -> str:
    """The `max` of XREVRANGE for a jobs page: `+` (newest) or just before `cursor`."""
    if cursor is None:
        return "+"
    if not _STREAM_ID.match(cursor):
        raise _bad_cursor("not a cursor of this list (use the Link header's)")
    return "(" + cursor
