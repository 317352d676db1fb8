"""Many plants in one chipmunk space: the plant step of a lock-step in a few calls, not a few per plant.

Each plant steps bit for bit as it does in its own space and moves in and out with its contact's
warm-start impulses, except a contact broken in the last ``collision_persistence`` (3) steps, which
starts cold after a move. The invariants and the memory cost: docs/design.md. This relies on pymunk's
private cffi layer (pymunk is pinned).
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import pymunk
from pymunk._chipmunk_cffi import ffi, lib

from hybridviz.sim import compiled

CAPACITY = 32  # plants a space: one collision category bit each
_CONTACT_BYTES = ffi.sizeof("struct cpContact")
_GET = ffi.addressof(lib, "pmSpaceBodyGetIteratorFuncBatched")
_SET = ffi.addressof(lib, "pmSpaceBodySetIteratorFuncBatched")
_CHIPMUNK = tuple(int(ffi.cast("uintptr_t", ffi.addressof(lib, name)))
                  for name in ("cpBodyEachArbiter", "cpArbiterTotalImpulse", "cpArbiterGetShapes"))
"""The addresses of the chipmunk functions the compiled contact sensors call (pymunk's own library)."""
_ARBITER_FIELDS = ("e", "u", "surface_vr", "count", "n", "swapped", "state", "processCollision")


def can_share(plant) -> bool:
    """Whether `plant` can step in a shared space bit for bit: the lean step and at most one contact
    that can touch (one arbiter: a plant's arbiter is solved before its constraints whatever the other
    plants'), with any number of holes and grasps (constraints that touch only the plant's own bodies),
    whose inverse-dynamics sensor reads the state the shared step leaves."""
    return plant._lean and plant.shareable and [s[0] for s in plant.sensors].count("surface") <= 1


def space_signature(space: pymunk.Space) -> tuple:
    """The space parameters chipmunk's step depends on (plants share a space only where they match)."""
    return (tuple(space.gravity), space.iterations, space.collision_slop, space.collision_bias,
            space.collision_persistence, space.damping)


def _batch(fields: int, values: np.ndarray) -> tuple:
    """pymunk's batched-call argument over the floats of `values` (float64, C order), which its body
    iterators read or write in place; Python owns every part (the tuple keeps them alive). pymunk grows
    a float array one push before it is full, so a getter's `values` must hold two floats more than
    it pushes."""
    floats = ffi.new("pmFloatArray *")
    floats.arr = ffi.cast("cpFloat *", ffi.from_buffer(values))
    floats.max = values.size
    ints = ffi.new("pmIntArray *")  # unused by these fields
    data = ffi.new("pmBatchedData *")
    data.fields, data.floatArray, data.intArray = fields, floats, ints
    return data, floats, ints, values


class SharedSpace:
    """A pymunk space for the plants of one lock-step (equal scene: equal dt and space parameters).

    ``plants`` are the members in the order of the lock-step's rows; :meth:`step` takes their torques
    (H, n_robot) and leaves their joint state, wrench and contact flag in ``raw`` (H, 2 n_robot + 3k + 1,
    the row layout of ``batch._Group``); :meth:`sync` writes them into the plants.
    """

    def __init__(self, template):
        own = template.space
        space = self.space = pymunk.Space()
        space.gravity = own.gravity
        space.iterations = own.iterations
        space.collision_slop = own.collision_slop
        space.collision_bias = own.collision_bias
        space.collision_persistence = own.collision_persistence
        space.damping = own.damping
        self.signature = space_signature(space)
        self.dt = template.dt
        # Warm starting scales cached impulses by dt / the previous dt (0 before a space's first step:
        # none). A plant that stepped in its own space has them at dt; one that did not has none.
        lib.cpSpaceSetCurrentTimeStep(space._space, self.dt)
        self.nr = template.n_robot
        self.k3 = 3 * len(template.sensors)
        self._layout_of = (tuple(s[0] for s in template.sensors), tuple(template.parent), tuple(template.base_angle))
        self.surface = any(s[0] == "surface" for s in template.sensors)
        self.surface_at = next((ci for ci, s in enumerate(template.sensors) if s[0] == "surface"), 0)  # its contact
        self.dynamic = bool(template._dynamic)  # holes and grasps: the inverse-dynamics sensor
        # Their sensor, compiled (one structure for every member: accepts), or each member's reference.
        self._structure = template._structure
        self._rows = (None if template._compiled is None or compiled.plant is None
                      else partial(compiled.plant.rows, template._compiled))
        self.plants: list = []  # in the lock-step's row order
        self._blocks: list = []  # in the order of their constraints in chipmunk's array
        self._bits: dict[int, int] = {}  # id(plant) -> its category bit
        self._layout = None  # the body order and buffers, rebuilt after a change
        self.raw = np.zeros((0, 2 * self.nr + self.k3 + 1))
        self.version = 0  # counts membership changes

    def accepts(self, plant) -> bool:
        return (can_share(plant) and plant.dt == self.dt and plant.n_robot == self.nr
                and 3 * len(plant.sensors) == self.k3 and space_signature(plant.space) == self.signature
                and (tuple(s[0] for s in plant.sensors), tuple(plant.parent), tuple(plant.base_angle)) == self._layout_of
                and (not self.dynamic or plant._structure == self._structure))

    # ----------------------------------------------------------------------------- membership
    def bind(self, plants: list) -> list:
        """Make `plants` the members, in this order: release the others, admit the missing ones; return
        the members. A plant whose contact broke within the last steps is not admitted yet (the
        module docstring): it steps in its own space until the contact closes or is forgotten."""
        if len(plants) == len(self.plants) and all(a is b for a, b in zip(plants, self.plants)):
            return self.plants
        keep = {id(p) for p in plants}
        for p in [p for p in self.plants if id(p) not in keep]:
            self.release(p)
        for p in plants:
            if p._host is not self and not _recently_broken(p):
                self.admit(p)
        members = [p for p in plants if p._host is self]
        index = {id(p): i for i, p in enumerate(self.plants)}
        self.raw = self.raw[[index[id(p)] for p in members]]
        self.plants = members
        self._changed()
        return members

    def admit(self, plant) -> None:
        """Move `plant` (its own space's or another shared space's) into this space."""
        if len(self.plants) >= CAPACITY:
            raise ValueError(f"a shared space holds at most {CAPACITY} plants (one collision bit each)")
        if not self.accepts(plant):
            raise ValueError("this plant cannot share this space (another scene, or not can_share)")
        if plant._host is not None:
            plant._host.release(plant)
        row = plant.read_state()
        bit = min(set(range(CAPACITY)) - set(self._bits.values()))
        shape_filter = pymunk.ShapeFilter(categories=1 << bit, mask=1 << bit)
        for shape in plant.objects[2]:
            shape.filter = shape_filter
        _move(plant, plant.space, self.space)
        self._bits[id(plant)] = bit
        self.plants.append(plant)
        self._blocks.append(plant)
        self.raw = np.vstack([self.raw, [*row[0], *row[1], *plant._wrench, plant.in_contact]])
        plant._host = self
        self._changed()

    def release(self, plant, keep_contact: bool = True) -> None:
        """Move `plant` back into its own space, with its state as this space last stepped it (and its
        contact, unless `keep_contact` is False: a plant nobody steps again, whose contact would only
        take a contact buffer)."""
        i = next(k for k, p in enumerate(self.plants) if p is plant)
        self._sync_one(i)
        # Chipmunk removes a constraint by moving the array's last one into its slot, which would
        # reorder another plant's constraints (the solver's order within a plant). So the plants after
        # this one in the array go first, last constraint first (each removal then takes the array's
        # end), and come back in order after.
        k = next(k for k, p in enumerate(self._blocks) if p is plant)
        after = self._blocks[k + 1:]
        if after:
            self.space.remove(*reversed([c for p in after for c in p.objects[1]]))
        _move(plant, self.space, plant.space, keep_contact)
        if after:
            self.space.add(*[c for p in after for c in p.objects[1]])
        del self._blocks[k]
        plant._host = None
        del self.plants[i]
        del self._bits[id(plant)]
        self.raw = np.delete(self.raw, i, axis=0)
        self._changed()

    def _changed(self) -> None:
        self._layout = None
        self.version += 1

    def _prepare(self) -> tuple:
        """The order in which chipmunk iterates the bodies (pymunk's BODY_ID: the Body's handle), the
        batched calls' buffers, and the index maps of the joints' torques, angles and rates."""
        ids, no_floats = ffi.new("pmBatchedData *"), ffi.new("pmFloatArray *")
        ids.fields, ids.floatArray = lib.BODY_ID, no_floats
        ids.intArray = handles = lib.pmIntArrayNew(len(self.space.bodies) + 2)
        lib.cpSpaceEachBody(self.space._space, _GET, ids)
        order = [int(x) for x in ffi.unpack(handles.arr, handles.num)]
        lib.pmIntArrayFree(handles)
        count = len(order)
        position = {handle: k for k, handle in enumerate(order)}
        template = self.plants[0]
        nr, child, parent = self.nr, template._child, template.parent
        # The net torque of body j is tau_j - tau_child (Plant.step_values): tau @ net.
        net = np.eye(nr)
        for j, c in enumerate(child):
            if c >= 0:
                net[c, j] = -1.0
        torques = np.zeros(count)
        setter = _batch(lib.TORQUE, torques)
        # The getter writes (angle, rate) pairs into `bodies` itself: rows 0..count-1 in chipmunk's
        # order, two spare rows (pymunk grows its array one push before it is full: it never does
        # here), then one row (base angle, 0) per base joint. A joint's (angle, rate) is its body's row
        # less its parent body's row or its base row.
        bases = [j for j, p in enumerate(parent) if p < 0]
        bodies = np.zeros((count + 2 + len(bases), 2))
        bodies[count + 2:, 0] = [template.base_angle[j] for j in bases]
        getter = _batch(lib.ANGLE | lib.ANGULAR_VELOCITY, bodies[:count + 2])
        own, less = [], []
        for plant in self.plants:
            rows = [position[_handle(body)] for body in plant.bodies]
            own += rows
            less += [rows[p] if p >= 0 else count + 2 + bases.index(j) for j, p in enumerate(parent)]
        where = np.array(own, dtype=np.intp)
        sensors = [p._lean_sensors for p in self.plants]
        return (net, setter, torques, where, getter, bodies, np.array(less, dtype=np.intp), sensors,
                self._compiled_sensors(sensors))

    def _compiled_sensors(self, sensors: list) -> tuple | None:
        """The compiled sensors' arguments (``_lockstep.surface_sensors``: the members' body and foot
        pointers, whether the foot is the body's only shape, the surface normals), or None: the Python
        callbacks read them (no compiled loops, or no contact)."""
        kernel = compiled.lockstep
        if kernel is None or not self.surface:
            return None
        data = [s[0][2] for s in sensors]  # (body, callback, acc, nx, ny, foot, single) each
        pointers = np.array([[int(ffi.cast("uintptr_t", d[0])), int(ffi.cast("uintptr_t", d[5]))] for d in data],
                            dtype=np.uint64)
        return (kernel.surface_sensors, np.ascontiguousarray(pointers[:, 0]), np.ascontiguousarray(pointers[:, 1]),
                np.array([d[6] for d in data], dtype=bool), np.array([d[3:5] for d in data], dtype=float))

    # ----------------------------------------------------------------------------------- step
    def step(self, tau: np.ndarray) -> np.ndarray:
        """Apply joint torques tau (H, n_robot) [N m] to the members for one step dt; return ``raw``.

        The same numbers as each member's ``Plant.step_values``: each body gets its net joint torque
        ``tau_i - tau_child``, a joint angle is the body's angle less its parent's (the base angle at a
        base), and the wrench and contact flag come from the foot's arbiters, or the holes' and grasps'
        wrenches from the robots' inverse dynamics over the step (the state before it is ``raw``'s).
        """
        checked = self._layout is not None
        if not checked:
            self._layout = self._prepare()
        net, setter, torques, where, getter, bodies, less, sensors, fast = self._layout
        torques[where] = (tau @ net).ravel()
        space = self.space._space
        setter[1].num = 0  # the setter reads the buffer from its start
        lib.cpSpaceEachBody(space, _SET, setter[0])
        if checked:
            lib.cpSpaceStep(space, self.dt)
        else:  # pymunk's own step once after a change: it checks the new bodies' masses and moments
            self.space.step(self.dt)
        getter[1].num = 0
        lib.cpSpaceEachBody(space, _GET, getter[0])
        H, nr = len(self.plants), self.nr
        joints = (bodies[where] - bodies[less]).reshape(H, nr, 2)
        raw = np.empty_like(self.raw)
        raw[:, :2 * nr] = joints.transpose(0, 2, 1).reshape(H, 2 * nr)  # theta, then theta_dot
        if self.surface and self.k3 > 3:  # with holes or grasps: their entries are written below
            raw[:, 2 * nr:-1] = 0.0
        # The surface's (f_x, f_y, m) and the contact flag: written in place where they are the row's end.
        c0, alone = 2 * nr + 3 * self.surface_at, self.k3 == 3
        if fast is not None:  # the same sums, compiled (hybridviz/sim/_lockstep.c)
            read, bodies_at, feet, single, normals = fast
            out = raw if alone else np.empty((H, 4))
            read(bodies_at, feet, single, normals, out, H, c0 if alone else 0, out.shape[1], self.dt, *_CHIPMUNK)
            if not alone:
                raw[:, c0:c0 + 3], raw[:, -1] = out[:, :3], out[:, 3]
        elif self.surface:
            dt, each, null, readings = self.dt, lib.cpBodyEachArbiter, ffi.NULL, []
            for ((_, _, (body, callback, acc, nx, ny, _, _)),) in sensors:
                acc[0] = acc[1] = 0.0
                acc[2] = 0
                each(body, callback, null)
                fx, fy = acc[0] / dt, acc[1] / dt
                # The moment about the foot is ignored, as in Plant.step_values.
                readings.append((-fx, -fy, 0.0, bool(acc[2]) and fx * nx + fy * ny > 0.0))
            if alone:
                raw[:, 2 * nr:] = readings
            else:
                readings = np.array(readings, dtype=float).reshape(H, 4)
                raw[:, c0:c0 + 3], raw[:, -1] = readings[:, :3], readings[:, 3]
        else:
            raw[:, 2 * nr:] = 0.0
            raw[:, -1] = 1.0
        if self.dynamic:
            self._dynamic_sensors(raw, tau)
        self.raw = raw
        return raw

    def _dynamic_sensors(self, raw: np.ndarray, tau: np.ndarray) -> None:
        """The members' hole and grasp wrenches into `raw` (the state after the step; ``self.raw`` the
        state before it): one compiled call for all, each member's reference where it is refused."""
        nr, H = self.nr, len(self.plants)
        tau = np.ascontiguousarray(tau, dtype=float)
        solved = np.zeros(H, dtype=bool)
        if self._rows is not None:
            self._rows(self.raw, raw, tau, solved, H, raw.shape[1], self.dt)
        for i in np.flatnonzero(~solved).tolist():
            plant, before, row = self.plants[i], self.raw[i].tolist(), raw[i].tolist()
            wrench = row[2 * nr:-1]
            try:
                plant._reference_wrenches(before[:nr], before[nr:2 * nr], row[nr:2 * nr], tau[i].tolist(), wrench)
            except np.linalg.LinAlgError:  # a state past saving (not finite): this member's reading only is lost
                for ci in plant._dynamic:
                    wrench[3 * ci:3 * ci + 3] = [math.nan] * 3
            raw[i, 2 * nr:-1] = wrench

    def sync(self) -> None:
        """Write the members' state, wrench and contact flag (``raw``) into the plants."""
        for i in range(len(self.plants)):
            self._sync_one(i)

    def _sync_one(self, i: int) -> None:
        plant, row, nr = self.plants[i], self.raw[i].tolist(), self.nr
        plant._state = (row[:nr], row[nr:2 * nr])
        plant._wrench = row[2 * nr:-1]
        plant.in_contact = bool(row[-1])


def _handle(body: pymunk.Body) -> int:
    return int(ffi.cast("uintptr_t", lib.cpBodyGetUserData(body._body)))


def _move(plant, source: pymunk.Space, target: pymunk.Space, keep_contact: bool = True) -> None:
    """Move the plant's bodies, constraints and shapes from `source` to `target`, with the contact it
    touched at source's last step (a contact cached longer is dropped: the module docstring)."""
    bodies, constraints, shapes = plant.objects
    saved = _save_arbiters(source, shapes) if keep_contact else []
    if target is plant.space:  # back home: its own space has not stepped since the plant left
        lib.cpSpaceSetCurrentTimeStep(target._space, lib.cpSpaceGetCurrentTimeStep(source._space))
        # Restoring a contact takes a fresh contact buffer; chipmunk reuses its oldest one only once
        # it is more than collision_persistence steps old, and allocates another (32 KiB, for good)
        # otherwise. The empty space's clock moves on, so its buffers count as old: nothing in it
        # refers to them.
        stamp = lib.cpSpaceGetTimestamp(target._space) + target.collision_persistence + 2
        lib.cpSpaceSetTimestamp(target._space, stamp)
    source.remove(*shapes, *constraints, *bodies)
    target.add(*bodies)
    target.add(*constraints)
    target.add(*shapes)
    stamp = lib.cpSpaceGetTimestamp(target._space)
    for a, b, fields, contacts in saved:
        arbiter = lib.cpArbiterNew(a._shape, b._shape)
        for name, value in fields.items():
            setattr(arbiter, name, value)
        arbiter.stamp = stamp
        count = fields["count"]
        arbiter.contacts = lib.cpContactArrAlloc(count)
        ffi.memmove(arbiter.contacts, contacts, count * _CONTACT_BYTES)
        lib.cpSpaceAddCachedArbiter(target._space, arbiter)  # copies the contacts, frees ours


def _recently_broken(plant) -> bool:
    """Whether a contact of `plant` broke within the last ``collision_persistence`` steps (chipmunk
    still caches it: a move would forget it)."""
    space = plant._host.space if plant._host is not None else plant.space
    mine = {_pointer(s._shape) for s in plant.objects[2]}
    if not mine:
        return False
    stamp = lib.cpSpaceGetTimestamp(space._space)
    return any(arbiter.stamp != stamp for arbiter in space._get_arbiters() if _pointer(arbiter.a) in mine)


def _pointer(cdata) -> int:
    return int(ffi.cast("uintptr_t", cdata))


def _save_arbiters(space: pymunk.Space, shapes: list) -> list:
    """The arbiters of `shapes` that `space`'s last step touched, as (shape a, shape b, fields, contacts)."""
    if not shapes:
        return []
    by_pointer = {_pointer(s._shape): s for s in shapes}
    stamp = lib.cpSpaceGetTimestamp(space._space)
    saved = []
    for arbiter in space._get_arbiters():
        a, b = by_pointer.get(_pointer(arbiter.a)), by_pointer.get(_pointer(arbiter.b))
        if a is None and b is None:
            continue
        if a is None or b is None:
            raise ValueError("a plant's shape touches a shape of another plant")
        if arbiter.stamp != stamp or arbiter.count == 0:
            continue  # broken before the last step: dropped (the module docstring)
        fields = {name: getattr(arbiter, name) for name in _ARBITER_FIELDS}
        fields["surface_vr"] = (arbiter.surface_vr.x, arbiter.surface_vr.y)
        fields["n"] = (arbiter.n.x, arbiter.n.y)
        contacts = ffi.buffer(arbiter.contacts, arbiter.count * _CONTACT_BYTES)[:]
        saved.append((a, b, fields, contacts))
    return saved
