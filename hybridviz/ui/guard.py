"""What a client sends is checked here before viser or a session sees it.

viser 1.1.1 applies a ``GuiUpdateMessage`` to any property of any input (a slider's ``max`` as well
as its value), enforces neither a slider's bounds nor a dropdown's options, builds a camera from any
numbers (an image height of 0 divides by zero later) and buffers any upload a client announces. A
raw websocket client can send all of that. :func:`install` wraps the handlers viser registered on
one connection: a value is clamped into its control's bounds or refused (the tab is told, and its
widget set back to the server's value); a camera message that is not finite or has no image is
dropped; an upload larger than ``MAX_UPLOAD_BYTES`` is refused; a gizmo pose that is not 4 + 3 finite
numbers (a quaternion of norm 0 included) is refused. Nothing refused reaches a callback.

The checks read viser's private handler lists (``_incoming_handlers``), pinned to viser 1.1.1;
``tests/test_protocol.py`` sends each hostile message over a raw websocket and fails if one passes.
"""

from __future__ import annotations

import html
import inspect
import math
import numbers
import time

MAX_UPLOAD_BYTES = 2_000_000  # a snapshot is ~20 kB; anything this large is not one
MAX_UPLOADS_IN_FLIGHT = 2  # per client
MAX_TEXT = 10_000  # characters of a text input
MAX_GIZMO_COORDINATE = 1e6  # [m] a gizmo position further out is no drag (the session clamps dr far below)
NOTIFY_EVERY = 2.0  # [s] at most one "refused" notification per client this often (a flood says once)


class Refused(Exception):
    """A value a client sent that no control of ours accepts; the text says why (one line)."""


def checked_value(handle, value):
    """Return `value` as the control `handle` accepts it (clamped into a slider's or a number's
    bounds), or raise :class:`Refused` saying why (not a finite number, not one of the options...)."""
    import viser

    label = getattr(handle, "label", "") or "a control"
    if isinstance(handle, (viser.GuiSliderHandle, viser.GuiNumberHandle)):
        number = _finite(value, label)
        low, high = handle.min, handle.max
        if low is not None:
            number = max(number, float(low))
        if high is not None:
            number = min(number, float(high))
        return type(handle.value)(number) if isinstance(handle.value, int) else number
    if isinstance(handle, (viser.GuiDropdownHandle, viser.GuiButtonGroupHandle)):
        options = tuple(handle.options)
        if not isinstance(value, str) or value not in options:
            raise Refused(f"{label!r}: {_short(value)} is not one of its options ({', '.join(options)})")
        return value
    if isinstance(handle, (viser.GuiCheckboxHandle, viser.GuiButtonHandle)):
        if not isinstance(value, bool):
            raise Refused(f"{label!r}: expected true or false, got {_short(value)}")
        return value
    if isinstance(handle, viser.GuiTextHandle):
        if not isinstance(value, str) or len(value) > MAX_TEXT or "\x00" in value:
            raise Refused(f"{label!r}: expected text of at most {MAX_TEXT} characters")
        return value
    if isinstance(handle, (viser.GuiVector2Handle, viser.GuiVector3Handle)):
        current = tuple(handle.value)
        if not isinstance(value, (list, tuple)) or len(value) != len(current):
            raise Refused(f"{label!r}: expected {len(current)} numbers, got {_short(value)}")
        numbers_ = [_finite(v, label) for v in value]
        for i, bounds in enumerate((handle.min, handle.max)):
            if bounds is not None:
                pick = max if i == 0 else min
                numbers_ = [pick(v, float(b)) for v, b in zip(numbers_, bounds)]
        return tuple(numbers_)
    raise Refused(f"{label!r}: this control takes no value from the page")


def _finite(value, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise Refused(f"{label!r}: expected a number, got {_short(value)}")
    number = float(value)  # an int of any size: OverflowError is not a number we take either
    if not math.isfinite(number):
        raise Refused(f"{label!r}: expected a finite number, got {_short(value)}")
    return number


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def file_label(name) -> str:
    """An uploaded file's name as a message names it: one printable line of at most 60 characters
    (the name is the client's: it may hold anything)."""
    text = "".join(c if c.isprintable() else "?" for c in str(name or "")).strip() or "the uploaded file"
    return text if len(text) <= 60 else text[:57] + "..."


def markdown_text(text: str) -> str:
    """`text` for a Markdown element, with no HTML and no links: viser renders Markdown's raw HTML (an
    iframe, a script in srcdoc, a style, a form) and any link scheme (a data: link), so ``&``, ``<``
    and ``>`` become entities and ``[`` and ``]`` are escaped (with ``\\`` first): they show as the
    characters typed. Emphasis stays (a teacher may write **bold**)."""
    escaped = html.escape(str(text), quote=False).replace("\\", "\\\\")
    return escaped.replace("[", "\\[").replace("]", "\\]")


# --------------------------------------------------------------------------------------------------
# Wrapping one connection's handlers


def install(conn, notify) -> None:
    """Check every GUI update, camera message and upload that `conn` (an infra connection, before
    its first message is served) sends; `notify(title, body)` tells its tab what was refused."""
    from viser import _messages

    limiter = _Limiter(notify)
    _wrap(conn, _messages.GuiUpdateMessage, lambda cb, m: _gui_update(cb, m, limiter))
    _wrap(conn, _messages.ViewerCameraMessage, lambda cb, m: _camera_ok(m))
    _wrap(conn, _messages.FileTransferStartUpload, lambda cb, m: _upload_start(cb, m, conn.client_id, limiter))
    _wrap(conn, _messages.FileTransferPart, lambda cb, m: _upload_part(cb, m))
    _wrap(conn, _messages.TransformControlsUpdateMessage, lambda cb, m: _gizmo_ok(cb, m, limiter))


def install_server(server) -> None:
    """The same checks for the GUI shared by every client (``server.gui``), messages from anyone."""
    from viser import _messages

    interface = server._websock_server
    limiter = _Limiter(lambda title, body: None)
    _wrap(interface, _messages.GuiUpdateMessage, lambda cb, m: _gui_update(cb, m, limiter))
    _wrap(interface, _messages.FileTransferStartUpload,
          lambda cb, m: _upload_start(cb, m, None, limiter))
    _wrap(interface, _messages.FileTransferPart, lambda cb, m: _upload_part(cb, m))
    _wrap(interface, _messages.TransformControlsUpdateMessage, lambda cb, m: _gizmo_ok(cb, m, limiter))


def _wrap(interface, message_cls, allow) -> None:
    """Replace each handler of `message_cls` by one that runs it only when ``allow(handler, message)``
    is true; a callable answer is called after the handler ran (an echo that must follow viser's)."""
    handlers = interface._incoming_handlers.get(message_cls, [])
    for i, cb in enumerate(handlers):
        if getattr(cb, "_hybridviz_guarded", False):
            continue

        async def guarded(client_id, message, cb=cb):
            try:
                ok = allow(cb, message)
            except Exception:  # noqa: BLE001 - a message we cannot even inspect is not served
                ok = False
            if not ok:
                return
            if inspect.iscoroutinefunction(cb):
                await cb(client_id, message)
            else:
                cb(client_id, message)
            if callable(ok):
                ok()

        guarded._hybridviz_guarded = True
        handlers[i] = guarded


class _Limiter:
    """Tell a tab what was refused, at most once per NOTIFY_EVERY seconds for each title (a flood of
    bad messages must not become a flood of notifications)."""

    def __init__(self, notify):
        self._notify, self._last = notify, {}

    def __call__(self, title: str, body: str) -> None:
        now = time.monotonic()
        if now - self._last.get(title, -math.inf) >= NOTIFY_EVERY:
            self._last[title] = now
            try:
                self._notify(title, body)
            except Exception:  # noqa: BLE001 - the tab is gone
                pass


def _gui_update(cb, message, limiter) -> bool:
    """Allow a GUI update that sets only ``value``, to a value its control accepts (clamped in
    place); refuse anything else, and set the sender's widget back to the server's value."""
    gui = getattr(cb, "__self__", None)
    handle = gui._gui_input_handle_from_uuid.get(message.uuid) if gui is not None else None
    if handle is None:
        return True  # viser ignores an unknown element itself
    updates = message.updates
    if not isinstance(updates, dict) or set(updates) != {"value"}:
        refusal = "only a control's value can be changed from the page"
    else:
        try:
            value = checked_value(handle, updates["value"])
        except Refused as exc:
            refusal = str(exc)
        else:
            if value == updates["value"]:  # in bounds (a whole number from the page becomes a float)
                message.updates = {"value": value}
                return True
            message.updates = {"value": value}
            limiter("Value clamped", f"{handle.label!r} takes {_short(handle.min)} to {_short(handle.max)}; "
                    f"it is now {_short(value)}.")
            return lambda: _send_back(gui, message.uuid, value)  # the sender shows the clamped value
    limiter("Value refused", f"{refusal}; the server keeps {_short(handle.value)}.")
    _send_back(gui, message.uuid, handle.value)
    return False


def _send_back(gui, uuid: str, value) -> None:
    from viser import _messages

    try:
        gui._websock_interface.queue_message(_messages.GuiUpdateMessage(uuid, {"value": value}))
    except Exception:  # noqa: BLE001 - the connection closed meanwhile
        pass


def _camera_ok(message) -> bool:
    """A camera the session can fit a view to: finite numbers, an image of at least one pixel."""
    try:
        values = [*message.wxyz, *message.position, *message.look_at, *message.up_direction,
                  message.fov, message.near, message.far]
        if len(values) != 16 or not all(_is_real(v) and math.isfinite(v) for v in values):
            return False
        sizes = (message.image_height, message.image_width)
        return all(isinstance(s, int) and not isinstance(s, bool) and 0 < s <= 100_000 for s in sizes) \
            and 0.0 < message.fov < math.pi and 0.0 <= message.near < message.far
    except TypeError:
        return False


def _gizmo_ok(cb, message, limiter) -> bool:
    """A gizmo pose the session can read: a quaternion of 4 finite numbers, not all zero (any
    other norm is the same rotation), and a position of 3 finite numbers within
    MAX_GIZMO_COORDINATE. viser stores whatever arrives as the gizmo's pose, and a pose of the wrong
    shape or of text broke every later read of it (the drag thread raised on each drag). A refused
    pose is not stored, and the sender's gizmo is sent back to the pose the server holds."""
    wxyz, position = getattr(message, "wxyz", None), getattr(message, "position", None)
    ok = (isinstance(wxyz, (list, tuple)) and len(wxyz) == 4 and all(_is_real(v) and math.isfinite(v) for v in wxyz)
          and any(v != 0 for v in wxyz)
          and isinstance(position, (list, tuple)) and len(position) == 3
          and all(_is_real(v) and math.isfinite(v) and abs(v) <= MAX_GIZMO_COORDINATE for v in position))
    if not ok:
        limiter("Drag refused", f"the gizmo pose {_short(position)}, {_short(wxyz)} is not a position of 3 finite "
                "numbers and a rotation of 4; the drag was ignored")
        _gizmo_back(cb, getattr(message, "name", None))
    return ok


def _gizmo_back(cb, name) -> None:
    """Send the gizmo `name` back to its server-side pose on the connection `cb` serves (viser's
    owner-scoped handler closes over its scene API, which holds the gizmo's handle)."""
    from viser import _messages

    try:
        api = inspect.getclosurevars(cb).nonlocals.get("self")
        handle = api._handle_from_transform_controls_name.get(name)
        if handle is None:
            return
        interface = api._websock_interface
        interface.queue_message(_messages.SetPositionMessage(name, tuple(float(v) for v in handle.position)))
        interface.queue_message(_messages.SetOrientationMessage(name, tuple(float(v) for v in handle.wxyz)))
    except Exception:  # noqa: BLE001 - not a scene API we know (another viser): nothing to send back
        pass


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _upload_start(cb, message, client_id, limiter) -> bool:
    """An upload of at most MAX_UPLOAD_BYTES in a plausible number of parts, a few at a time."""
    gui = getattr(cb, "__self__", None)
    size, parts = message.size_bytes, message.part_count
    if not (isinstance(size, int) and isinstance(parts, int)) or isinstance(size, bool) \
            or not 0 <= size <= MAX_UPLOAD_BYTES or not 0 <= parts <= max(1, size):
        limiter("Upload refused", f"a snapshot file is at most {MAX_UPLOAD_BYTES // 1000} kB; "
                "this one was not read")
        return False
    if gui is not None:
        states = getattr(gui, "_current_file_upload_states", {})
        if sum(1 for s in list(states.values()) if s.get("client_id") == client_id) >= MAX_UPLOADS_IN_FLIGHT:
            limiter("Upload refused", "another upload of this tab is still under way")
            return False
    return True


def _upload_part(cb, message) -> bool:
    """A part of a transfer under way that does not take it past its announced size."""
    gui = getattr(cb, "__self__", None)
    states = getattr(gui, "_current_file_upload_states", None)
    if states is None:
        return True
    state = states.get(message.transfer_uuid)
    if state is None:
        return False
    content = message.content
    return isinstance(content, (bytes, bytearray)) and \
        state["transferred_bytes"] + len(content) <= state["total_bytes"]
