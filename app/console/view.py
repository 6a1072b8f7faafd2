"""The View folder: what each colour of the scene shows, what to draw, and the camera back home;
and the short "how to" a first visit reads."""

from __future__ import annotations

import html

from app.console.panel import Desk, Panel
from app.console.scene import COLOURS, LAYERS, LEGEND

HOW_TO = """\
1. **Teach**: *Start step* records the rope as the camera sees it; *Add left/right waypoint*,
   then drag its gizmo (the arm follows; a pose into the table or the other arm is refused and
   snaps back), set the gripper, **Save step**. Ctrl+Z / Ctrl+Shift+Z undo and redo.
2. **Repeat**: *Reset rope* lays a rope the first step can match; *Plan* previews the warped
   trajectory (scrub it with the slider: nothing moves); *Repeat one step* or *whole task* runs
   it. **Stop** (or Escape) halts the arms.
3. When no step matches, the console asks for a **recovery**; failures are kept in **Review**.
"""
"""The panel's first-visit guide."""

SHOWN = {"cloud": "Camera cloud", "rope": "Tracked rope", "grid": "Warped grid", "goal": "Goal"}
"""The View folder's checkbox of each layer of ``app.console.scene.LAYERS``."""


def legend_html() -> str:
    """The scene's colours (``app.console.scene.LEGEND``) as swatches with what they show."""
    rows = []
    for key, what in LEGEND.items():
        r, g, b = COLOURS[key]
        rows.append(
            f"<div style='font-size:0.75em;margin:1px 0'><span style='display:inline-block;width:18px;"
            f"height:8px;background:rgb({r},{g},{b});margin-right:6px'></span>{html.escape(what)}</div>"
        )
    return f"<div class='ropecpd-legend' style='padding:0 12px'>{''.join(rows)}</div>"


class ViewPanel(Panel):
    """The legend, a checkbox per layer of the scene, and Reset view."""

    def __init__(self, desk: Desk):
        super().__init__(desk)
        gui, guard = desk.gui, desk.actions.guard
        self.legend = gui.add_html(legend_html())
        self.layers = {}
        for layer in LAYERS:
            box = gui.add_checkbox(SHOWN[layer], initial_value=True)
            box.on_update(guard(lambda _, layer=layer, box=box: self.scene.show(layer, bool(box.value))))
            self.layers[layer] = box
        gui.add_button("Reset view").on_click(guard(lambda _: self.scene.reset_view()))
