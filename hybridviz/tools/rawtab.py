"""A browser tab without a browser: viser's websocket protocol with viser's own message classes.

For the checks of what a hostile or careless client can do (``tests/test_protocol.py``) and the
soak's connects and drops: connect as the browser does (subprotocol ``viser-v<version>``, then a
``ViewerCameraMessage``), read the GUI elements the session builds (by label), send any message.
Traffic goes to 127.0.0.1 only; every wait is bounded.
"""

from __future__ import annotations

import asyncio
import time

from hybridviz.ui import protocol
from hybridviz.ui.protocol import camera_message, decode as _decode, encode as _encode

GUI_KINDS = ("GuiSliderMessage", "GuiDropdownMessage", "GuiButtonGroupMessage", "GuiButtonMessage",
             "GuiCheckboxMessage", "GuiNumberMessage", "GuiUploadButtonMessage")


class RawTab:
    """One websocket client of the app: ``uuids`` maps a GUI element's label to its uuid,
    ``values`` its last value the server sent, ``notifications`` the titles and bodies received,
    ``gizmos`` each transform control's name, owner and last pose the server sent (by name)."""

    def __init__(self, ws):
        self.ws = ws
        self.uuids: dict[str, str] = {}
        self.values: dict[str, object] = {}
        self.notifications: list[tuple[str, str]] = []
        self.gizmos: dict[str, dict] = {}
        self._by_uuid: dict[str, str] = {}

    @classmethod
    async def open(cls, port: int, camera=True, timeout: float = 30.0) -> "RawTab":
        """Connect; with `camera`, send the first camera message (the server then builds the session)."""
        ws = await protocol.connect(port, timeout)
        tab = cls(ws)
        if camera:
            await tab.send(camera_message())
        return tab

    async def send(self, message) -> None:
        await self.ws.send(_encode(message))

    async def set_value(self, label: str, value, **extra) -> None:
        """Send a GuiUpdateMessage for the element labelled `label` (extra: other properties too)."""
        vm = protocol.messages()

        await self.send(vm.GuiUpdateMessage(uuid=self.uuids[label], updates={"value": value, **extra}))

    async def read(self, seconds: float) -> None:
        """Read what the server sends for `seconds`."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), left)
            except asyncio.TimeoutError:
                return
            self._track(_decode(frame))

    async def read_until(self, labels, timeout: float = 30.0) -> None:
        """Read until every label in `labels` has been seen (or `timeout`: TimeoutError)."""
        end = time.monotonic() + timeout
        while not all(label in self.uuids for label in labels):
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"the session never sent {sorted(set(labels) - set(self.uuids))}")
            try:
                frame = await asyncio.wait_for(self.ws.recv(), left)
            except asyncio.TimeoutError:
                continue
            self._track(_decode(frame))

    def _track(self, messages: list[dict]) -> None:
        for m in messages:
            kind = m["type"]
            if kind in GUI_KINDS:
                label = m["props"]["label"]
                self.uuids[label] = m["uuid"]
                self._by_uuid[m["uuid"]] = label
                if "value" in m:
                    self.values[label] = m["value"]
            elif kind == "GuiUpdateMessage" and "value" in m.get("updates", {}) and m["uuid"] in self._by_uuid:
                self.values[self._by_uuid[m["uuid"]]] = m["updates"]["value"]
            elif kind == "TransformControlsMessage":
                self.gizmos[m["name"]] = {"name": m["name"], "owner": m.get("owner", ""),
                                          "position": (0.0, 0.0, 0.0), "wxyz": (1.0, 0.0, 0.0, 0.0)}
            elif kind in ("SetPositionMessage", "SetOrientationMessage") and m.get("name") in self.gizmos:
                key = "position" if kind == "SetPositionMessage" else "wxyz"
                self.gizmos[m["name"]][key] = tuple(m[key])
            elif kind == "NotificationShowMessage":
                props = m.get("props", {})
                self.notifications.append((props.get("title", ""), props.get("body", "")))

    async def drag(self, name: str, wxyz, position, end: bool = True) -> None:
        """Drag the gizmo `name` to a pose (start, one update, and the end unless `end` is false),
        as the page sends it; the values are sent as given (a hostile client's too)."""
        vm = protocol.messages()
        owner = self.gizmos[name]["owner"]
        await self.send(vm.TransformControlsDragStartMessage(name=name, owner=owner))
        await self.send(vm.TransformControlsUpdateMessage(name=name, wxyz=wxyz, position=position, owner=owner))
        if end:
            await self.send(vm.TransformControlsDragEndMessage(name=name, owner=owner))

    async def close(self) -> None:
        await self.ws.close()
