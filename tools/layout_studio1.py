"""The fleet layout for Foxglove Studio 1.x and Lichtblick (the open-source Foxglove).

``docs/foxglove_layout.json`` is written with foxglove-sdk's layout API, in the
format of today's Foxglove app: a tree of ``split`` containers with
proportions. Foxglove Studio 1.x (the last open-source release, 1.87) and its
fork Lichtblick import an older format instead: a react-mosaic binary tree
(``first`` / ``second`` / ``splitPercentage``) of panel ids, with each panel's
config in ``configById``. This module turns the first into the second, so the
same panels open there (``docs/foxglove_layout_studio1.json``), and so that
``tests/test_foxglove_studio.py`` can open a log in Foxglove Studio 1.48 itself.

    python -m tools.foxglove layout --studio1 A B C > docs/foxglove_layout_studio1.json
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from base.errors import LogError

#: Panel type in the foxglove-sdk layout -> panel id prefix in Studio 1.x.
PANEL_TYPES = {"ThreeDee": "3D", "Log": "RosOut", "Plot": "Plot", "StateTransitions": "StateTransitions",
               "RawMessages": "RawMessages", "Table": "Table"}


def studio1_layout(layout: Mapping[str, Any]) -> dict[str, Any]:
    """Convert a foxglove-sdk layout (parsed JSON) to the Studio 1.x layout format.

    Parameters
    ----------
    layout : mapping
        ``{"version": 1, "content": {...}}`` as written by ``foxglove.layouts.Layout.to_json``.

    Returns
    -------
    dict
        ``{"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}``.
        Panel ids are ``<type>!<n>`` in depth-first order; each panel's title is kept as
        ``foxglovePanelTitle``. An n-way split becomes nested two-way splits with the
        same proportions.

    Raises
    ------
    LogError
        On a panel type with no Studio 1.x equivalent here, or an empty split.
    """
    config_by_id: dict[str, dict[str, Any]] = {}

    def node(content: Mapping[str, Any]) -> Any:
        if content.get("type") == "panel":
            kind = PANEL_TYPES.get(str(content.get("panelType")))
            if kind is None:
                raise LogError(f"layout: panel type {content.get('panelType')!r} has no Studio 1.x "
                               f"equivalent here (known: {', '.join(PANEL_TYPES)})")
            pid = f"{kind}!{len(config_by_id)}"
            config = dict(content.get("config", {}))
            if kind == "3D":
                for key in ("scene", "transforms", "layers", "topics"):
                    config.setdefault(key, {})
            elif kind == "RosOut":
                config.setdefault("searchTerms", [])
            if content.get("title"):
                config["foxglovePanelTitle"] = content["title"]
            config_by_id[pid] = config
            return pid
        items = content.get("items") or []
        if not items:
            raise LogError("layout: a split container with no items")
        return _split(str(content["direction"]), [float(i.get("proportion", 1.0)) for i in items],
                      [node(i["content"]) for i in items])

    return {"configById": config_by_id, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1.0}, "layout": node(layout["content"])}


def _split(direction: str, weights: Sequence[float], nodes: Sequence[Any]) -> Any:
    """Nested two-way mosaic splits giving ``nodes`` the shares ``weights`` along ``direction``."""
    if len(nodes) == 1:
        return nodes[0]
    return {"direction": direction, "first": nodes[0], "second": _split(direction, weights[1:], nodes[1:]),
            "splitPercentage": 100.0 * weights[0] / sum(weights)}
