"""ctypes views of dexflow messages, built at run time from `dexflow schema layouts`.

The Rust definitions (dexflow-schemas) are the single source of truth: this module never spells a
field layout by hand. It asks the `dexflow` binary for the layouts (JSON), builds one
`ctypes.Structure` per type (nested structs and arrays included, explicit padding where the Rust
layout has it), checks that every field offset, the size and the alignment equal the Rust ones,
and attaches the static `type_name()` that iceoryx2's Python binding sends as the payload type
name, so that a service opened from Python matches the one the Rust side created.

    import dexflow_iox
    types = dexflow_iox.load_types("target/debug/dexflow")
    Pose = types["dexflow.Pose.v1"]

It also holds the small helpers the Python tools share (iceoryx2 config with the dexflow prefix,
text of a `FrameName`).
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
from typing import Any, Dict, Iterable, List, Mapping, Optional, Type

__all__ = [
    "LayoutError",
    "PREFIX_ENV",
    "build_types",
    "frame_name",
    "iceoryx_config",
    "load_layouts",
    "load_types",
    "remove_domain_counter_if_unused",
    "to_dict",
]

#: Environment variable with the iceoryx2 prefix of a dexflow run (replaces `iox2_`).
PREFIX_ENV = "DEXFLOW_IOX_PREFIX"

_PRIMITIVES: Dict[str, Any] = {
    "u8": ctypes.c_uint8,
    "u16": ctypes.c_uint16,
    "u32": ctypes.c_uint32,
    "u64": ctypes.c_uint64,
    "i8": ctypes.c_int8,
    "i16": ctypes.c_int16,
    "i32": ctypes.c_int32,
    "i64": ctypes.c_int64,
    "f32": ctypes.c_float,
    "f64": ctypes.c_double,
}

_PAD_PREFIX = "_dexflow_pad"


class LayoutError(RuntimeError):
    """The layouts JSON is malformed, or a ctypes structure does not reproduce the Rust layout."""


def load_layouts(dexflow_exe: str) -> List[Dict[str, Any]]:
    """Runs `dexflow schema layouts` and returns its list of type layouts."""
    try:
        out = subprocess.run(
            [dexflow_exe, "schema", "layouts"],
            check=True,
            capture_output=True,
            text=True,
            timeout=60,
        )
    except FileNotFoundError as e:
        raise LayoutError(f"cannot run `{dexflow_exe} schema layouts`: {e}") from e
    except subprocess.CalledProcessError as e:
        raise LayoutError(
            f"`{dexflow_exe} schema layouts` exited with {e.returncode}: {e.stderr.strip()}"
        ) from e
    except subprocess.TimeoutExpired as e:
        raise LayoutError(f"`{dexflow_exe} schema layouts` did not answer within 60 s") from e
    try:
        doc = json.loads(out.stdout)
        types = doc["types"]
    except (ValueError, KeyError, TypeError) as e:
        raise LayoutError(f"`{dexflow_exe} schema layouts` printed no {{\"types\": [...]}} JSON: {e}") from e
    if not isinstance(types, list):
        raise LayoutError("`types` in the layouts JSON is not a list")
    return types


def load_types(dexflow_exe: str) -> Dict[str, Type[ctypes.Structure]]:
    """Returns `{type_name: ctypes.Structure subclass}` for every type `dexflow_exe` knows."""
    return build_types(load_layouts(dexflow_exe))


def _split_array(ty: str) -> Optional[tuple]:
    """`[T; N]` -> (`T`, N); anything else -> None. `T` may itself be an array."""
    ty = ty.strip()
    if not (ty.startswith("[") and ty.endswith("]")):
        return None
    inner = ty[1:-1]
    elem, sep, count = inner.rpartition(";")
    if not sep:
        raise LayoutError(f"array type `{ty}` has no `; N`")
    try:
        n = int(count.strip())
    except ValueError as e:
        raise LayoutError(f"array type `{ty}` has a bad length `{count.strip()}`") from e
    if n < 0:
        raise LayoutError(f"array type `{ty}` has a negative length")
    return elem.strip(), n


def _class_name(type_name: str) -> str:
    """`dexflow.Pose.v1` -> `Pose_v1` (a valid Python identifier)."""
    parts = type_name.split(".")
    if parts and parts[0] == "dexflow":
        parts = parts[1:]
    name = "_".join(parts) or "Anonymous"
    name = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return name if not name[0].isdigit() else "_" + name


def _align_up(n: int, a: int) -> int:
    return (n + a - 1) // a * a


def build_types(layouts: Iterable[Mapping[str, Any]]) -> Dict[str, Type[ctypes.Structure]]:
    """Builds and checks one ctypes structure per layout (layouts may come in any order)."""
    by_name: Dict[str, Mapping[str, Any]] = {}
    for layout in layouts:
        try:
            name = layout["type_name"]
            layout["size"], layout["align"], layout["fields"]
        except (KeyError, TypeError) as e:
            raise LayoutError(f"layout entry without {e}: {layout!r}") from e
        if name in by_name:
            raise LayoutError(f"type `{name}` is listed twice")
        by_name[name] = layout

    built: Dict[str, Type[ctypes.Structure]] = {}
    in_progress: List[str] = []

    def ctype_of(ty: str, where: str) -> Any:
        ty = ty.strip()
        arr = _split_array(ty)
        if arr is not None:
            elem, n = arr
            return ctype_of(elem, where) * n
        if ty in _PRIMITIVES:
            return _PRIMITIVES[ty]
        if ty in by_name:
            return struct_of(ty)
        raise LayoutError(f"{where}: unknown type `{ty}`")

    def struct_of(name: str) -> Type[ctypes.Structure]:
        if name in built:
            return built[name]
        if name in in_progress:
            raise LayoutError(f"type `{name}` contains itself: {' -> '.join(in_progress + [name])}")
        in_progress.append(name)
        try:
            built[name] = _build_struct(by_name[name], ctype_of)
        finally:
            in_progress.pop()
        return built[name]

    for name in by_name:
        struct_of(name)
    return built


def _build_struct(layout: Mapping[str, Any], ctype_of: Any) -> Type[ctypes.Structure]:
    name: str = layout["type_name"]
    size = int(layout["size"])
    align = int(layout["align"])
    if align <= 0 or align & (align - 1):
        raise LayoutError(f"{name}: alignment {align} is not a power of two")
    if size % align:
        raise LayoutError(f"{name}: size {size} is not a multiple of its alignment {align}")

    fields = sorted(layout["fields"], key=lambda f: int(f["offset"]))
    # Alignment the fields ask for on their own; Rust's may be lower (repr(packed(N))).
    natural = max([ctypes.alignment(ctype_of(f["type"], f"{name}.{f['name']}")) for f in fields] or [1])
    pack = align if align < natural else None
    if align > natural:
        raise LayoutError(
            f"{name}: Rust aligns it to {align} bytes but its fields only need {natural}; "
            "ctypes cannot raise a structure's alignment (repr(align) is not supported)"
        )

    def eff_align(t: Any) -> int:
        a = ctypes.alignment(t)
        return min(a, pack) if pack else a

    cfields: List[tuple] = []
    seen = set()
    end = 0
    pads = 0
    for f in fields:
        fname = f["name"]
        where = f"{name}.{fname}"
        if not isinstance(fname, str) or not fname.isidentifier():
            raise LayoutError(f"{where}: field name is not a Python identifier")
        if fname in seen:
            raise LayoutError(f"{where}: field listed twice")
        if fname.startswith(_PAD_PREFIX) or fname == "type_name":
            raise LayoutError(f"{where}: field name clashes with a name this module uses")
        seen.add(fname)
        t = ctype_of(f["type"], where)
        offset = int(f["offset"])
        if offset < end:
            raise LayoutError(f"{where}: offset {offset} overlaps the previous field (ends at {end})")
        if offset % eff_align(t):
            raise LayoutError(f"{where}: offset {offset} is not a multiple of its alignment {eff_align(t)}")
        if _align_up(end, eff_align(t)) != offset:
            # The gap is larger than the alignment padding ctypes would insert: make it explicit.
            cfields.append((f"{_PAD_PREFIX}{pads}", ctypes.c_uint8 * (offset - end)))
            pads += 1
        cfields.append((fname, t))
        end = offset + ctypes.sizeof(t)
    if end > size:
        raise LayoutError(f"{name}: fields end at byte {end}, past the Rust size {size}")
    if _align_up(end, align) != size:
        cfields.append((f"{_PAD_PREFIX}{pads}", ctypes.c_uint8 * (size - end)))

    namespace: Dict[str, Any] = {
        "_fields_": cfields,
        "__doc__": f"ctypes view of `{name}` ({size} bytes, align {align}), from `dexflow schema layouts`.",
        "__module__": __name__,
        "type_name": staticmethod(lambda _n=name: _n),
        "__repr__": _struct_repr,
    }
    if pack:
        namespace["_pack_"] = pack
        namespace["_layout_"] = "ms"  # what `_pack_` means; Python >= 3.14 wants it said
    cls = type(_class_name(name), (ctypes.Structure,), namespace)
    _verify(cls, name, size, align, fields)
    return cls


def _verify(cls: Any, name: str, size: int, align: int, fields: List[Mapping[str, Any]]) -> None:
    problems = []
    if ctypes.sizeof(cls) != size:
        problems.append(f"size {ctypes.sizeof(cls)} != Rust {size}")
    if ctypes.alignment(cls) != align:
        problems.append(f"alignment {ctypes.alignment(cls)} != Rust {align}")
    for f in fields:
        got = getattr(cls, f["name"]).offset
        if got != int(f["offset"]):
            problems.append(f"field `{f['name']}` at offset {got} != Rust {f['offset']}")
    if problems:
        raise LayoutError(f"ctypes layout of `{name}` differs from the Rust one: " + "; ".join(problems))


def _struct_repr(self: ctypes.Structure) -> str:
    return f"{type(self).__name__}({to_dict(self)!r})"


def to_dict(value: Any) -> Any:
    """A plain Python value (dicts, lists, numbers) of a ctypes structure, array or scalar.
    A `dexflow.FrameName.v1` becomes its text."""
    if isinstance(value, ctypes.Structure):
        tn = type(value).type_name() if hasattr(type(value), "type_name") else None
        if tn == "dexflow.FrameName.v1":
            return frame_name(value)
        return {
            n: to_dict(getattr(value, n)) for n, _ in value._fields_ if not n.startswith(_PAD_PREFIX)
        }
    if isinstance(value, ctypes.Array):
        return [to_dict(v) for v in value]
    return value


def frame_name(value: Any) -> str:
    """The text of a `dexflow.FrameName.v1` (NUL padded UTF-8; invalid UTF-8 reads as empty)."""
    raw = bytes(value.bytes)
    raw = raw.split(b"\0", 1)[0]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return ""


def iceoryx_config(iox2: Any) -> Any:
    """The iceoryx2 config a dexflow run uses: the global one, with the prefix from
    `DEXFLOW_IOX_PREFIX` when set. `iox2` is the imported `iceoryx2` module.

    Note: `iox2.config.global_config()` returns a copy, and `config.global_cfg` a handle into that
    copy, so the prefix must be set through the same `config` object that is handed to the node.
    """
    config = iox2.config.global_config()
    prefix = os.environ.get(PREFIX_ENV)
    if prefix:
        config.global_cfg.prefix = iox2.FileName.new(prefix)
        got = config.global_cfg.prefix.to_string()
        if got != prefix:
            raise RuntimeError(f"iceoryx2 did not take the prefix {prefix!r} (it has {got!r})")
    return config


def remove_domain_counter_if_unused(iox2: Any, config: Any) -> None:
    """Removes the iceoryx2 node counter of a `DEXFLOW_IOX_PREFIX` domain when no node of it is
    left, as `dexflow run` does on exit (a node's own files go with it; this 16-byte segment,
    `<prefix>..._node.<version>.global_mgmt` in /dev/shm, outlives every node). Call it after the
    last port and node of this process are gone. Does nothing for the default prefix."""
    prefix = os.environ.get(PREFIX_ENV)
    if not prefix:
        return
    try:
        if iox2.Node.list(iox2.ServiceType.Ipc, config):
            return
    except Exception:  # cannot tell: leave it
        return
    try:
        names = os.listdir("/dev/shm")
    except OSError:
        return
    for n in names:
        if n.startswith(prefix) and n.endswith(".global_mgmt") and "_node." in n:
            try:
                os.unlink(os.path.join("/dev/shm", n))
            except OSError:
                pass


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 2:
        print(f"usage: {sys.argv[0]} PATH/TO/dexflow", file=sys.stderr)
        sys.exit(2)
    for tn, c in sorted(load_types(sys.argv[1]).items()):
        print(f"{tn}: {c.__name__} size {ctypes.sizeof(c)} align {ctypes.alignment(c)}")
