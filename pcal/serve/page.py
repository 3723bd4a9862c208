"""The labelling page: a viser server showing a :class:`LabellingSession` in the browser.

Each browser tab is a viser client with its own place (scan, voxel, selection, colouring);
all tabs share the session, so labels saved in one show in the others. Callbacks are
``async`` and never await: viser runs them one at a time on its event loop, in the order the
keys arrived, so two tabs never write the store at once. A tab is served only where its
websocket carries the page's token from a page of the server's own origin
(:mod:`pcal.serve.guard`); an edit of a voxel that another tab changed since this tab drew it
is refused, and undo takes back the tab's own edits.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import viser

from pcal.errors import OptionError, PcalError
from pcal.select.labelling import UNLABELLED, LabellingSession, ScanWork, VoxelQuery
from pcal.serve import guard, view
from pcal.serve.keys import DIGITS, IGNORED, IGNORED_KEY, KeyMap

COLOR_MODES = ("intensity", "prediction")
#: How long the camera takes to fly to a voxel.
FLIGHT_SECONDS = 0.4
#: The brush's starting radius (metres around the click's ray): 0.4 of a 0.25 m voxel.
BRUSH_RADIUS = 0.1
#: The brush radii the slider offers (metres).
BRUSH_RANGE = (0.01, 0.25)
#: World-space point sizes (metres): the scan, the other queried voxels, the current voxel
#: (a 0.25 m voxel's points, about 5 cm apart, each still its own square).
SCAN_POINT, QUERY_POINT, VOXEL_POINT = 0.012, 0.03, 0.03
#: The points of the scan inside the neighbourhood box (smaller than the voxel's own).
NEAR_POINT = 0.018
#: The focus view: the neighbourhood box's side (metres: default, range), the point size
#: factors the panel offers, the height slice's range (metres about the voxel's centre).
BOX_SIZE, BOX_RANGE = 2.0, (0.5, 10.0)
POINT_SCALE_RANGE = (0.25, 4.0)
SLICE_RANGE = (-5.0, 5.0)
#: How the scan outside the box is drawn: dimmed (faded) or not at all (hidden).
REST_MODES = ("faded", "hidden")
#: What Shift / Ctrl + drag does: a rectangle, brush strokes while dragging, or a lasso.
TOOLS = ("rectangle", "brush", "lasso")
#: The points a lasso keeps (its path, sampled as the pointer moves).
LASSO_POINTS = 2000
#: The side of the cube about the voxel on which a brush stroke or a lasso begins (metres).
PAINT_CUBE = 1.0
VIEWS = ("free", "top", "side")
#: A selected point's halo: this much wider than the point, this far behind it (metres).
HALO_SCALE, HALO_BEHIND = 1.8, 0.02
#: A script the page runs (from an image's error handler: viser draws HTML, not scripts): while
#: the websocket is down, a notice in large type covers the page and keys are held back, not
#: lost silently (viser reconnects by itself and the notice goes); and a key pressed on a
#: control that is not a text field (the Scan or tool dropdown, whose typing would only filter
#: its list) goes to the page's keys.
OFFLINE_GUARD = """<img src="data:," style="display:none" onerror="if (!window.pcalOffline) {
window.pcalOffline = true;
const veil = document.createElement('div');
veil.id = 'pcal-offline';
veil.style.cssText = 'position:fixed;inset:0;z-index:100000;display:none;align-items:center;' +
  'justify-content:center;text-align:center;background:rgba(0,0,0,0.8);color:#fff;' +
  'font:bold 44px sans-serif;padding:40px';
veil.textContent = 'Not connected to pcal: keys are not sent. Every saved voxel is in the ' +
  'store; this page goes on by itself when the server is back.';
document.body.appendChild(veil);
const offline = () => [...document.querySelectorAll('div')].some((d) =>
  !d.childElementCount && (d.textContent === 'Connecting...' || d.textContent === 'Inactive'));
setInterval(() => { veil.style.display = offline() ? 'flex' : 'none'; }, 250);
window.addEventListener('keydown', (e) => {
  if (offline()) { e.preventDefault(); e.stopImmediatePropagation(); }
}, true);
const own = ['ArrowUp', 'ArrowDown', 'Enter', 'Escape', 'Tab', ' '];
window.addEventListener('keydown', (e) => {
  const t = e.target;
  if (!e.isTrusted || !(t instanceof HTMLInputElement) || own.includes(e.key) ||
      !(t.readOnly || t.getAttribute('role') === 'combobox')) return;
  e.preventDefault(); e.stopImmediatePropagation(); t.blur();
  document.body.dispatchEvent(new KeyboardEvent('keydown', {key: e.key, code: e.code,
    shiftKey: e.shiftKey, ctrlKey: e.ctrlKey, altKey: e.altKey, metaKey: e.metaKey,
    bubbles: true}));
}, true);
}">"""
KEY_HELP = """**Keys** (click the scene first)

| key | does |
|---|---|
| 1..9, 0 | the class the palette shows by it (Shift: ten more): selected points, or all (saved) |
| X | ignored (noise, no class fits), as a class key |
| Enter | save the voxel as shown (accept the pre-filled labels) |
| → / ← | next / previous voxel |
| PgDn / PgUp | next / previous scan |
| Shift + drag | select: a rectangle, brush strokes or a lasso (the tool, B) |
| Shift + click | brush: select the points under the cursor |
| Ctrl (or Alt) + drag / click | the same, taking the points out of the selection |
| B | selection tool: rectangle / brush / lasso |
| I / Esc | invert / clear the selection |
| Z | undo (this tab's last edit) |
| C | colour by intensity / prediction |
| F / T / S | free / top / side view of the voxel |
| H | hide / fade the scan outside the neighbourhood box |
"""


@dataclass
class ClientView:
    """One tab's place in the session: scan, voxel, selected points, colouring, message."""

    client: viser.ClientHandle
    scan_id: str
    voxel: int = 0
    selection: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    color_mode: str = "intensity"
    message: str = ""
    gui: dict = field(default_factory=dict)
    nodes: dict = field(default_factory=dict)
    flight: asyncio.Task | None = None
    #: The focus view: box side, point size factor, height slice, the rest of the scan.
    box: float = BOX_SIZE
    point_scale: float = 1.0
    heights: tuple[float, float] = SLICE_RANGE
    rest: str = "faded"
    camera_view: str = "free"
    #: What the dimmed whole scan was last drawn for (scan, colouring, point size), and its
    #: points' colours then (the box's points take theirs from them).
    drawn_scan: tuple = ()
    scan_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    #: The selection tool, and the lasso's path while one is drawn.
    tool: str = "rectangle"
    lasso: list = field(default_factory=list)
    #: The version of the current voxel this tab last drew (its edits are made on it).
    seen: int = 0
    limit: guard.RateLimit = field(default_factory=guard.RateLimit)

    @property
    def editor(self) -> int:
        """The tab's id, as the session's undo knows it."""
        return self.client.client_id


class LabellingPage:
    """The page of ``session`` on ``server`` for tabs that bring ``token``; ``lock`` guards
    the session against the thread that closes it; ``keys`` label the classes (default: by
    the dataset's point counts); ``on_refused`` hears why a connection was refused."""

    def __init__(self, server: viser.ViserServer, session: LabellingSession,
                 lock: threading.Lock, token: str, keys: KeyMap | None = None,
                 on_refused: Callable[[str], None] | None = None) -> None:
        self.server = server
        self.session = session
        self.lock = lock
        self.token = token
        self.on_refused = on_refused
        self.keys = keys or default_keys(session)
        self.colors = [view.readable_rgb(c["color"]) for c in session.dataset.manifest.classes]
        self.views: dict[int, ClientView] = {}
        self.admitted: set[int] = set()
        server._websock_server.on_client_connect(self._admit)
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    # ---- per tab set-up -------------------------------------------------------------------

    async def _admit(self, connection) -> bool:
        """At a websocket's handshake (before it can send anything): refuse and close one
        without the token or from another origin; returns whether it is admitted."""
        # viser 1.1 keeps the handshake on its connection and offers no public way to it
        socket = self.server._websock_server._live_connections.get(connection.client_id)
        reason = "no connection" if socket is None else guard.refusal(
            self.token, socket.request.path, socket.request.headers)
        if reason is None:
            self.admitted.add(connection.client_id)
            return True
        if self.on_refused is not None:
            self.on_refused(reason)
        if socket is not None:
            await socket.close(1008, "refused by pcal")
        return False

    async def _connect(self, client: viser.ClientHandle) -> None:
        # a tab that reconnected while this page was being set up (a restarted server takes
        # connections before it registers _admit) is let in or refused here
        if client.client_id not in self.admitted and not await self._admit(client):
            return
        with self.lock:
            first = self._next_open(self.session.scan_ids[0], -1) or \
                (self.session.scan_ids[0], 0)
            v = ClientView(client, scan_id="")  # nothing shown yet: _go draws the scan
            if self.session.predict is not None:
                v.color_mode = "prediction"
            self.views[client.client_id] = v
            client.gui.configure_theme(dark_mode=True, control_width="large", show_logo=False)
            client.scene.set_up_direction("+z")
            self._go(v, *first)
            self._build_gui(v)
            self._bind_keys(v)
            client.camera.on_update(self._camera_moved)
            client.scene.on_rect_select(modifier="shift")(self._on(self._rectangle))
            client.scene.on_click(modifier="shift")(self._on(self._brush))
            for subtract in ("cmd/ctrl", "alt"):
                client.scene.on_rect_select(modifier=subtract)(self._on(self._rectangle))
                client.scene.on_click(modifier=subtract)(self._on(self._brush))
            self._refresh(v)

    async def _camera_moved(self, camera) -> None:
        """The selection's halo kept behind its points as the camera moves."""
        v = self.views.get(camera.client.client_id)
        if v is not None and v.selection.any():
            with self.lock:
                self._draw_halo(v)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.views.pop(client.client_id, None)
        self.admitted.discard(client.client_id)

    def _build_gui(self, v: ClientView) -> None:
        gui = v.client.gui
        gui.add_html(OFFLINE_GUARD)
        v.gui["title"] = gui.add_markdown("")
        v.gui["progress"] = gui.add_progress_bar(0.0)
        v.gui["scan"] = gui.add_dropdown("Scan", self._scan_options(),
                                          initial_value=self._scan_option(v.scan_id))
        v.gui["scan"].on_update(self._on(self._choose_scan))
        v.gui["status"] = gui.add_markdown("")
        v.gui["palette"] = gui.add_html("")
        with gui.add_folder("View"):
            v.gui["box"] = gui.add_slider("Neighbourhood box (m)", *BOX_RANGE, 0.25, BOX_SIZE)
            v.gui["box"].on_update(self._on(self._set_view))
            v.gui["point_scale"] = gui.add_slider("Point size", *POINT_SCALE_RANGE, 0.25, 1.0)
            v.gui["point_scale"].on_update(self._on(self._set_view))
            v.gui["heights"] = gui.add_multi_slider("Height slice (m about the voxel)",
                                                    *SLICE_RANGE, 0.05, SLICE_RANGE)
            v.gui["heights"].on_update(self._on(self._set_view))
            v.gui["tool"] = gui.add_dropdown("Selection tool (B)", TOOLS, initial_value=TOOLS[0])
            v.gui["tool"].on_update(self._on(self._choose_tool))
            for label, action in (("Free view (F)", self._fly), ("Top view (T)", self._top),
                                  ("Side view (S)", self._side),
                                  ("Hide / fade the rest (H)", self._toggle_rest)):
                gui.add_button(label).on_click(self._on(action))
        with gui.add_folder("Buttons", expand_by_default=False):
            for label, action in (("Save voxel (Enter)", self._accept),
                                  ("Next voxel (→)", self._next_voxel),
                                  ("Previous voxel (←)", self._previous_voxel),
                                  ("Undo (Z)", self._undo),
                                  ("Colour: intensity / prediction (C)", self._toggle_color)):
                gui.add_button(label).on_click(self._on(action))
            v.gui["brush"] = gui.add_slider("Brush radius (m)", *BRUSH_RANGE, 0.01,
                                            BRUSH_RADIUS)
            for class_id in self._palette_order():
                key = self.keys.label(class_id)
                gui.add_button(f"{key}: {self._name(class_id)}" if key else self._name(class_id),
                               color=self._rgb(class_id)
                               ).on_click(self._on(self._class_action(class_id)))
        gui.add_markdown(KEY_HELP)

    def _bind_keys(self, v: ClientView) -> None:
        gui = v.client.gui
        for class_id, key in sorted(self.keys.keys.items()):
            gui.add_command(f"Class {class_id}: {self._name(class_id)}", hotkey=key.hotkey,
                            modifier="shift" if key.shift else None
                            ).on_trigger(self._on(self._class_action(class_id)))
        gui.add_command("Ignored (noise, no class fits)", hotkey=IGNORED_KEY
                        ).on_trigger(self._on(self._class_action(IGNORED)))
        for label, key, action in (("Save voxel", "enter", self._accept),
                                   ("Next voxel", "arrowright", self._next_voxel),
                                   ("Previous voxel", "arrowleft", self._previous_voxel),
                                   ("Next scan", "pagedown", self._next_scan),
                                   ("Previous scan", "pageup", self._previous_scan),
                                   ("Invert selection", "I", self._invert),
                                   ("Clear selection", "escape", self._clear),
                                   ("Undo", "Z", self._undo),
                                   ("Colour by intensity / prediction", "C", self._toggle_color),
                                   ("Free view of the voxel", "F", self._fly),
                                   ("Top view of the voxel", "T", self._top),
                                   ("Side view of the voxel", "S", self._side),
                                   ("Hide / fade the scan outside the box", "H",
                                    self._toggle_rest),
                                   ("Selection tool: rectangle / brush / lasso", "B",
                                    self._next_tool)):
            gui.add_command(label, hotkey=key).on_trigger(self._on(action))

    def _on(self, action, drag: bool = False):
        """A viser callback running ``action(view, event)`` for the tab that sent the event,
        under the lock; a refused edit becomes the tab's message; the tab is redrawn. A
        ``drag``'s updates (~20 a second) are not counted against the tab's rate, and redraw
        only the selection."""

        async def callback(event) -> None:
            v = self.views.get(event.client.client_id) if event.client is not None else None
            if v is None:  # a tab gone, a refused one, or a value the server set (no client)
                return
            if not drag and not v.limit.take():  # one tab must not starve the others
                v.message = "Too many commands at once: some were dropped"
                return
            with self.lock:
                v.message = ""
                try:
                    action(v, event)
                except PcalError as e:
                    v.message = f"Not done: {e.reason}"
                (self._refresh_selection if drag else self._refresh)(v)

        return callback

    # ---- actions: (view, event) -> None ---------------------------------------------------

    def _class_action(self, class_id: int):
        def label(v: ClientView, event) -> None:
            if v.selection.any():
                count = int(v.selection.sum())
                was_saved = self._query(v).saved
                self.session.label(v.scan_id, v.voxel, class_id, points=v.selection,
                                   editor=v.editor, seen=v.seen)
                v.message = (f"{count} selected points: {self._name(class_id)} " +
                             ("(saved again)" if was_saved else "(I selects the others, "
                                                                 "Enter saves)"))
                if was_saved:
                    self._refresh_others(v)
            else:
                self.session.label(v.scan_id, v.voxel, class_id, save=True, editor=v.editor,
                                   seen=v.seen)
                self._after_save(v)
        return label

    def _accept(self, v: ClientView, event) -> None:
        self.session.save(v.scan_id, v.voxel, editor=v.editor, seen=v.seen)
        self._after_save(v)

    def _next_voxel(self, v: ClientView, event) -> None:
        self._step_voxel(v, +1)

    def _previous_voxel(self, v: ClientView, event) -> None:
        self._step_voxel(v, -1)

    def _next_scan(self, v: ClientView, event) -> None:
        self._step_scan(v, +1)

    def _previous_scan(self, v: ClientView, event) -> None:
        self._step_scan(v, -1)

    def _choose_scan(self, v: ClientView, event) -> None:
        value = v.gui["scan"].value
        scan_id = value.split(" ")[0] if isinstance(value, str) else ""
        if scan_id not in self.session.progress.queried:
            raise OptionError("scan", f"{str(value)[:60]!r} is not a scan of round "
                                      f"{self.session.round}")
        if scan_id != v.scan_id:
            self._go(v, scan_id, 0)

    def _invert(self, v: ClientView, event) -> None:
        v.selection = ~v.selection

    def _clear(self, v: ClientView, event) -> None:
        self._select_none(v)

    def _undo(self, v: ClientView, event) -> None:
        touched = self.session.undo(v.editor)
        if touched is None:
            v.message = "Nothing of this tab's to undo"
            return
        self._go(v, *touched)
        self._refresh_others(v)

    def _toggle_color(self, v: ClientView, event) -> None:
        if self.session.predict is None:
            v.message = "No model predictions to colour by (start with --checkpoint)"
            return
        v.color_mode = COLOR_MODES[1 - COLOR_MODES.index(v.color_mode)]
        self._draw_surroundings(v)

    def _fly(self, v: ClientView, event) -> None:
        v.camera_view = "free"
        self._fly_to(v)

    def _top(self, v: ClientView, event) -> None:
        v.camera_view = "top"
        self._fly_to(v)

    def _side(self, v: ClientView, event) -> None:
        v.camera_view = "side"
        self._fly_to(v)

    def _toggle_rest(self, v: ClientView, event) -> None:
        v.rest = REST_MODES[1 - REST_MODES.index(v.rest)]
        self._draw_surroundings(v)

    def _next_tool(self, v: ClientView, event) -> None:
        v.tool = TOOLS[(TOOLS.index(v.tool) + 1) % len(TOOLS)]
        v.gui["tool"].value = v.tool
        self._draw_paint_surface(v)

    def _choose_tool(self, v: ClientView, event) -> None:
        tool = v.gui["tool"].value
        if tool not in TOOLS:
            raise OptionError("Selection tool", f"{str(tool)[:40]!r} is not one of "
                                                f"{', '.join(TOOLS)}")
        v.tool = tool
        self._draw_paint_surface(v)

    def _drag(self, v: ClientView, event) -> None:
        """A brush stroke (the points under the pointer, as it moves) or a lasso (its path,
        the points inside it at the end) of Shift / Ctrl / Alt + drag."""
        screen = guard.vector(event.end_screen_pos, 2, "drag")
        camera = v.client.camera
        pinhole = view.Camera(camera.position, camera.wxyz, camera.fov, camera.aspect)
        xyz = self._work(v).scan.points[self._query(v).points, :3]
        if v.tool == "brush":
            radius = guard.number_in(v.gui["brush"].value, *BRUSH_RANGE, "Brush radius")
            _select(v, view.near_ray(xyz, *pinhole.ray(screen), radius), event)
            return
        if event.phase == "start":
            v.lasso = []
        if len(v.lasso) < LASSO_POINTS:
            v.lasso.append(screen)
        if event.phase == "end" and len(v.lasso) >= 3:
            _select(v, view.in_polygon(pinhole, xyz, np.array(v.lasso)), event)
            v.lasso = []

    def _set_view(self, v: ClientView, event) -> None:
        """The panel's box side, point size and height slice, checked, then drawn."""
        v.box = guard.number_in(v.gui["box"].value, *BOX_RANGE, "Neighbourhood box")
        v.point_scale = guard.number_in(v.gui["point_scale"].value, *POINT_SCALE_RANGE,
                                        "Point size")
        low, high = (guard.number_in(h, *SLICE_RANGE, "Height slice")
                     for h in guard.vector(v.gui["heights"].value, 2, "Height slice"))
        v.heights = (min(low, high), max(low, high))
        self._draw_surroundings(v)

    def _rectangle(self, v: ClientView, event) -> None:
        camera = v.client.camera
        pinhole = view.Camera(camera.position, camera.wxyz, camera.fov, camera.aspect)
        corners = [guard.vector(c, 2, "rectangle") for c in (event.screen_min,
                                                             event.screen_max)]
        xyz = self._work(v).scan.points[self._query(v).points, :3]
        _select(v, view.in_rectangle(pinhole, xyz, *corners), event)

    def _brush(self, v: ClientView, event) -> None:
        origin = guard.vector(event.ray_origin, 3, "click")
        direction = guard.vector(event.ray_direction, 3, "click")
        if not np.linalg.norm(direction) > 0:
            raise OptionError("click", "has no direction")
        radius = guard.number_in(v.gui["brush"].value, *BRUSH_RANGE, "Brush radius")
        xyz = self._work(v).scan.points[self._query(v).points, :3]
        _select(v, view.near_ray(xyz, origin, direction, radius), event)

    # ---- moving about ---------------------------------------------------------------------

    def _work(self, v: ClientView) -> ScanWork:
        return self.session.work(v.scan_id)

    def _query(self, v: ClientView) -> VoxelQuery:
        return self._work(v).voxels[v.voxel]

    def _after_save(self, v: ClientView) -> None:
        """After a voxel is saved: on to the next open voxel (this scan first), and every
        tab's progress redrawn."""
        target = self._next_open(v.scan_id, v.voxel)
        if target is None:
            v.message = f"Round {self.session.round} is labelled: every queried voxel is saved"
        else:
            self._go(v, *target)
        self._refresh_others(v)

    def _next_open(self, scan_id: str, voxel: int) -> tuple[str, int] | None:
        """The first unsaved voxel after (scan_id, voxel), going on through the scans."""
        ids = self.session.scan_ids
        start = ids.index(scan_id)
        for step in range(len(ids) + 1):
            candidate = ids[(start + step) % len(ids)]
            if self.session.progress.saved[candidate] == self.session.progress.queried[candidate]:
                continue
            voxels = self.session.work(candidate).voxels
            first = voxel + 1 if step == 0 else 0  # the last step: this scan again, from 0
            for index in range(first, len(voxels)):
                if not voxels[index].saved:
                    return candidate, index
        return None

    def _step_voxel(self, v: ClientView, step: int) -> None:
        count = len(self._work(v).voxels)
        index = v.voxel + step
        if 0 <= index < count:
            self._go(v, v.scan_id, index)
        else:
            self._step_scan(v, step, last=step < 0)

    def _step_scan(self, v: ClientView, step: int, last: bool = False) -> None:
        ids = self.session.scan_ids
        scan_id = ids[(ids.index(v.scan_id) + step) % len(ids)]
        self._go(v, scan_id, len(self.session.work(scan_id).voxels) - 1 if last else 0)

    def _go(self, v: ClientView, scan_id: str, voxel: int) -> None:
        self.session.voxel(scan_id, voxel)  # one the round has, before the tab moves
        v.scan_id, v.voxel = scan_id, voxel
        self._select_none(v)
        self._draw_surroundings(v)
        self._fly_to(v)

    def _select_none(self, v: ClientView) -> None:
        v.selection = np.zeros(len(self._query(v).points), bool)

    # ---- drawing --------------------------------------------------------------------------

    def _draw_surroundings(self, v: ClientView) -> None:
        """The scan about the voxel: inside the neighbourhood box (and its height slice) in
        full colour and larger, over the whole scan dimmed (sent once per scan, colouring
        and point size: a voxel's move sends only its box) or hidden; the box's edges."""
        work = self._work(v)
        points = work.scan.points
        drawn = (v.scan_id, v.color_mode, v.point_scale)
        if v.drawn_scan != drawn:  # colours over the whole scan: once, not at every voxel
            if v.color_mode == "prediction" and work.predicted is not None:
                v.scan_colors = view.class_rgb(work.predicted, self.colors)
            else:
                v.scan_colors = view.intensity_rgb(points[:, 3])
            self._points(v, "/scan", points[:, :3],
                         (v.scan_colors * view.SCAN_DIMMING).astype(np.uint8),
                         SCAN_POINT * v.point_scale)
            v.drawn_scan = drawn
        if "/scan" in v.nodes:
            v.nodes["/scan"].visible = v.rest == "faded"
        center = self._query(v).center
        near = view.in_box(points[:, :3], center, v.box, v.heights)
        self._points(v, "/near", points[near, :3], v.scan_colors[near],
                     NEAR_POINT * v.point_scale)
        half = np.full(3, v.box / 2)
        v.client.scene.add_line_segments(
            "/box", view.box_edges(center - half, center + half), view.BOX_RGB,
            thickness=1.5, thickness_units="screen")
        self._draw_paint_surface(v)

    def _draw_paint_surface(self, v: ClientView) -> None:
        """For the brush and lasso tools, an invisible cube about the voxel that takes
        Shift / Ctrl / Alt + drags begun on it (viser reports drags on meshes, not on points
        or empty space); kept small, as a software renderer pays for every pixel it covers.
        None for the rectangle, which viser draws itself."""
        if "/paint" in v.nodes:
            v.nodes.pop("/paint").remove()
        if v.tool == "rectangle":
            return
        cube = v.client.scene.add_box("/paint", dimensions=(PAINT_CUBE,) * 3, opacity=0.0,
                                      cast_shadow=False, receive_shadow=False,
                                      position=self._query(v).center)
        for modifier in ("shift", "cmd/ctrl", "alt"):
            cube.on_drag("left", modifier=modifier)(self._on(self._drag, drag=True))
        v.nodes["/paint"] = cube

    def _draw_queries(self, v: ClientView) -> None:
        """The queried voxels as boxes, their points (open ones highlighted, saved ones in
        their classes) and the current voxel's points in their labels or the selection."""
        work = self._work(v)
        xyz = work.scan.points[:, :3]
        others = [q for i, q in enumerate(work.voxels) if i != v.voxel]
        edges = np.concatenate([view.box_edges(q.lower, q.upper) for q in work.voxels])
        box_colors = [view.CURRENT_BOX_RGB if i == v.voxel else
                      view.SAVED_BOX_RGB if q.saved else view.OPEN_RGB
                      for i, q in enumerate(work.voxels)]
        v.client.scene.add_line_segments(
            "/boxes", edges, np.repeat(np.array(box_colors, np.uint8), 12 * 2, axis=0
                                       ).reshape(-1, 2, 3),
            thickness=3.0, thickness_units="screen")
        if others:
            points = np.concatenate([q.points for q in others])
            colors = np.concatenate([view.class_rgb(q.labels, self.colors) if q.saved else
                                     np.tile(np.array(view.OPEN_RGB, np.uint8), (len(q.points), 1))
                                     for q in others])
            self._points(v, "/queried", xyz[points], colors, QUERY_POINT * v.point_scale)
        elif "/queried" in v.nodes:  # a scan with one voxel: none from the scan before
            v.nodes.pop("/queried").remove()
        query = work.voxels[v.voxel]
        self._draw_halo(v)
        self._points(v, "/voxel", xyz[query.points], view.class_rgb(query.labels, self.colors),
                     VOXEL_POINT * v.point_scale)

    def _draw_halo(self, v: ClientView) -> None:
        """A ring in the selection's colour around each selected point: a wider point just
        behind it as the camera sees it, drawn before the voxel's own points (which keep
        their label colours)."""
        xyz = self._work(v).scan.points[self._query(v).points[v.selection], :3]
        try:
            eye = np.asarray(v.client.camera.position, np.float64)
        except AssertionError:  # the browser has not reported its camera yet
            eye = np.asarray(view.camera_pose(self._query(v).center, v.box)[0])
        away = xyz - eye
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-6)
        self._points(v, "/halo", xyz + HALO_BEHIND * v.point_scale * away,
                     np.tile(np.array(view.SELECTED_RGB, np.uint8), (len(xyz), 1)),
                     VOXEL_POINT * v.point_scale * HALO_SCALE)

    def _points(self, v: ClientView, name: str, xyz: np.ndarray, colors: np.ndarray,
                size: float) -> None:
        """Draw (or replace) the tab's point cloud ``name``, in float32 (float16, viser's
        default, moves a point 40 m out by up to 3 cm); none drawn where ``xyz`` is empty."""
        if not len(xyz):
            if name in v.nodes:
                v.nodes.pop(name).remove()
            return
        v.nodes[name] = v.client.scene.add_point_cloud(name, xyz, colors, point_size=size,
                                                       point_shading="flat",
                                                       precision="float32")

    def _fly_to(self, v: ClientView) -> None:
        """Fly the tab's camera to the tab's view of the current voxel (a new flight replaces
        one on its way; the first view of a tab jumps)."""
        position, look_at = view.view_pose(self._query(v).center, v.camera_view, v.box)
        if v.flight is not None:
            v.flight.cancel()
        camera = v.client.camera
        try:
            start = camera.position.copy(), camera.look_at.copy()
        except AssertionError:  # the browser has not reported its camera yet
            start = position, look_at
        v.flight = asyncio.get_running_loop().create_task(
            self._flight(v, start, (position, look_at)))

    async def _flight(self, v: ClientView, start: tuple, end: tuple) -> None:
        steps = view.flight_steps()
        for t in steps:
            with v.client.atomic():
                v.client.camera.position = start[0] + t * (end[0] - start[0])
                v.client.camera.look_at = start[1] + t * (end[1] - start[1])
            await asyncio.sleep(FLIGHT_SECONDS / len(steps))

    def _refresh(self, v: ClientView) -> None:
        """Redraw the tab's text and the current voxel."""
        session = self.session
        progress = session.progress
        query = self._query(v)
        v.seen = query.version  # what this tab shows now: its next edit is made on it
        saved, queried = progress.total_saved, progress.total_queried
        v.gui["title"].content = (f"**pcal annotate** · round {session.round} · "
                                  f"{saved} of {queried} voxels saved")
        v.gui["progress"].value = 100.0 * saved / queried
        options = self._scan_options()
        if tuple(options) != tuple(v.gui["scan"].options):  # only when progress changed
            v.gui["scan"].options = options
        v.gui["scan"].value = self._scan_option(v.scan_id)
        v.gui["status"].content = self._status(v)
        v.gui["palette"].content = self._palette(self._counts(query))
        self._draw_queries(v)

    def _refresh_selection(self, v: ClientView) -> None:
        """Redraw what a drag's update changes: the selection's count and halo."""
        v.gui["status"].content = self._status(v)
        self._draw_halo(v)

    def _counts(self, query: VoxelQuery) -> np.ndarray:
        """Points of the voxel per class id 0..C."""
        return np.bincount(query.labels + 1, minlength=len(self.session.class_names) + 2)[1:]

    def _status(self, v: ClientView) -> str:
        """The tab's status lines: where it is, the voxel's labels, the selection, the
        message."""
        query = self._query(v)
        counts = self._counts(query)
        labelled = ", ".join(f"{self._name(c)} {counts[c]}"
                             for c in range(len(self.session.class_names) + 1) if counts[c])
        state = "saved" if query.saved else "open"
        unlabelled = np.count_nonzero(query.labels == UNLABELLED)
        return (f"Scan **{v.scan_id}** · voxel **{v.voxel + 1} of {len(self._work(v).voxels)}** "
                f"({state}) · {len(query.points)} points\n\n"
                f"Labels: {labelled or 'none'}"
                f"{f', unlabelled {unlabelled}' if unlabelled else ''}\n\n"
                f"Selected: {int(v.selection.sum())} points ({v.tool})\n\n"
                f"View: {v.camera_view}, box {v.box:g} m, the rest {v.rest}\n\n"
                f"{v.message}")

    def _refresh_others(self, v: ClientView) -> None:
        for other in list(self.views.values()):
            if other is not v:
                self._refresh(other)

    def _name(self, class_id: int) -> str:
        return "ignored" if class_id == IGNORED else self.session.class_names[class_id - 1]

    def _rgb(self, class_id: int) -> tuple[int, int, int]:
        return view.IGNORED_RGB if class_id == IGNORED else tuple(self.colors[class_id - 1])

    def _palette_order(self) -> list[int]:
        """Class ids as the palette lists them: by key (digits, then Shift), the classes
        without a key, then ignored."""
        keyed = sorted(self.keys.keys, key=lambda c: (self.keys.keys[c].shift,
                                                      _digit_order(self.keys.keys[c].hotkey)))
        rest = [c for c in range(1, len(self.colors) + 1) if c not in self.keys.keys]
        return [*keyed, *rest, IGNORED]

    def _palette(self, counts: np.ndarray) -> str:
        """The classes as a table: colour, key, name, points of the voxel (``counts`` per id
        0..C), in :meth:`_palette_order`."""
        rows = "".join(
            f'<tr class="pcal-class" data-class="{i}"><td class="pcal-swatch" '
            f'style="background:rgb{self._rgb(i)};width:14px"></td>'
            f"<td><b>{self.keys.label(i)}</b></td><td>{self._name(i)}</td>"
            f"<td>{counts[i] or ''}</td></tr>"
            for i in self._palette_order())
        return f'<table style="font-size:12px;border-spacing:4px 1px">{rows}</table>'

    def _scan_option(self, scan_id: str) -> str:
        p = self.session.progress
        return f"{scan_id} ({p.saved[scan_id]}/{p.queried[scan_id]})"

    def _scan_options(self) -> list[str]:
        return [self._scan_option(s) for s in self.session.scan_ids]


def default_keys(session: LabellingSession) -> KeyMap:
    """The digits for the classes with the most points in the dataset's statistics of the
    store's split (the converted labels' counts)."""
    counts = session.dataset.manifest.point_counts.get(session.store.split, {})
    return KeyMap.by_frequency(session.class_names, counts)


def _digit_order(hotkey: str) -> tuple[int, str]:
    """1..9, 0 in keyboard order, then letters."""
    return (DIGITS.index(hotkey), "") if hotkey in DIGITS else (10, hotkey)


def _select(v: ClientView, picked: np.ndarray, event) -> None:
    """Add ``picked`` to the tab's selection (Shift) or take it out (Ctrl / Alt)."""
    if event.modifier == "shift":
        v.selection |= picked
    else:
        v.selection &= ~picked
