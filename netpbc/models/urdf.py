"""Agent models from URDF, through MuJoCo's own URDF compiler: :func:`from_urdf`.

The URDF is compiled by MuJoCo (``mujoco.MjModel.from_xml_string`` reads URDF) and then used
exactly like an MJCF model (:func:`~netpbc.models.from_mjcf`: same options, same
:class:`~netpbc.models.MJCFModel`). ``M``, ``C``, ``g`` come from each link's ``<inertial>``; the
geometry only matters to contacts in ``plant="mjx"``. Before compiling, netpbc

* resolves mesh file names: ``package://NAME/rel`` through ``package_dirs`` (and, as ROS
  tools do, the URDF's own folder and its parents), ``file://`` and relative paths from the
  URDF's folder;
* drops ``<visual>`` elements (MuJoCo discards visual geometry anyway; their meshes are never
  read) and, with ``missing_meshes="drop"``, ``<collision>`` elements whose mesh file is not
  there (named in the one warning); the default ``"error"`` refuses with the file, the link and
  the fix;
* adds MuJoCo's URDF extension ``<mujoco><compiler fusestatic="false" discardvisual="true"
  inertiafromgeom="false" strippath="false"/></mujoco>`` (attributes the URDF's own
  ``<mujoco><compiler>`` sets win): links on ``fixed`` joints stay bodies of their own (so
  ``body_mass`` has one entry per link, in MuJoCo's body order), and a link without
  ``<inertial>`` is massless, as URDF says (MuJoCo would otherwise give it the mass of its
  geometry at 1000 kg/m^3).

Joint types: ``revolute`` and ``continuous`` become hinges (``revolute`` with its ``<limit>`` as a
joint range, which acts in ``plant="mjx"`` only), ``prismatic`` a slide, ``fixed`` none;
``floating`` (a free joint) is refused by name, like an MJCF free joint. URDF has no actuators
MuJoCo reads (``<transmission>`` is ignored), so ``actuation`` defaults to ``"generalized"``:
every joint is driven by an ideal generalized force.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Mapping, Sequence

from .mjcf import MJCFError, MJCFModel, _Compiled, from_mjcf, load_error, source_string

MISSING_MESHES = ("error", "drop")
COMPILER_DEFAULTS = {"fusestatic": "false", "discardvisual": "true", "inertiafromgeom": "false", "strippath": "false"}


def from_urdf(
    source: Any,
    *,
    package_dirs: Mapping[str, Any] | Sequence[Any] | None = None,
    missing_meshes: str = "error",
    actuation: str = "generalized",
    **options,
) -> MJCFModel:
    """An agent model from URDF: a file path (``str`` or ``Path``) or the XML text itself.

    Args:
        source: path to a ``.urdf`` file, or a string holding the URDF (starts with ``<``).
        package_dirs: where ``package://NAME/...`` mesh URIs point: a mapping ``{NAME: folder}``,
            or folders that contain the package folder ``NAME`` (ROS's search path). The URDF's
            folder and its parents are searched too.
        missing_meshes: ``"error"`` (default): refuse a ``<collision>`` mesh whose file is not
            found (naming the file, the link and the fix); ``"drop"``: drop those collision
            elements (``M``, ``C``, ``g`` come from ``<inertial>``; only ``plant="mjx"``
            contacts lose them) and say so in the one warning.
        actuation: as in :func:`~netpbc.models.from_mjcf`; default ``"generalized"`` (URDF
            declares no actuators MuJoCo reads).
        **options: every other option of :func:`~netpbc.models.from_mjcf` (``body_mass``,
            ``body_inertia``, ``scale_inertia``, ``backend``, ``warn_constraints``).

    Returns:
        An :class:`~netpbc.models.MJCFModel`; ``q, v: (n,)`` with ``n`` the URDF's movable
        (revolute, continuous, prismatic) joints, in MuJoCo's dof order (the URDF's tree order).

    Raises:
        MJCFError: not a URDF, a missing mesh (``missing_meshes="error"``), MuJoCo's compiler
            error (its message kept, with the offending line), a floating joint, or any refusal
            of :func:`~netpbc.models.from_mjcf`.
    """
    import mujoco

    if missing_meshes not in MISSING_MESHES:
        raise MJCFError(f"from_urdf(missing_meshes=...) must be one of {MISSING_MESHES}, got {missing_meshes!r}.")
    text, base, desc = _read(source)
    root = _parse(text, desc)
    notes = _resolve_meshes(root, base, desc, _package_roots(package_dirs, base), missing_meshes)
    _add_compiler(root)
    xml = ET.tostring(root, encoding="unicode")
    try:
        mj = mujoco.MjModel.from_xml_string(xml)
    except Exception as err:  # MuJoCo's URDF compiler message
        raise load_error("from_urdf", f"URDF {desc}", err, text, None) from err
    return from_mjcf(_Compiled(mj, desc, tuple(notes)), actuation=actuation, **options)


def _read(source: Any) -> tuple[str, Path, str]:
    """``(URDF text, folder relative paths start from, description for messages)``."""
    source, is_xml = source_string(source, "from_urdf", "URDF")
    if is_xml:
        return source, Path.cwd(), "<URDF string>"
    path = Path(source)
    if not path.is_file():
        raise MJCFError(f"from_urdf: no URDF file {source!r} (resolved to {str(path.resolve())!r}); check the path.")
    return path.read_text(errors="replace"), path.resolve().parent, repr(source)


def _parse(text: str, desc: str) -> ET.Element:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        line = err.position[0]
        lines = text.splitlines()
        quote = f"\nline {line}: {lines[line - 1].strip()[:200]}" if 1 <= line <= len(lines) else ""
        raise MJCFError(f"from_urdf: URDF {desc} is not well-formed XML: {err}{quote}") from err
    if root.tag != "robot":
        raise MJCFError(
            f"from_urdf: {desc} has root element <{root.tag}>, but a URDF's is <robot>; for MJCF (<mujoco>) use "
            "netpbc.models.from_mjcf."
        )
    return root


def _package_roots(package_dirs, base: Path) -> tuple[dict, list]:
    """``({NAME: folder}, [folders holding packages])`` for ``package://`` URIs."""
    named, search = {}, []
    if isinstance(package_dirs, Mapping):
        named = {str(k): Path(v) for k, v in package_dirs.items()}
    elif isinstance(package_dirs, (str, os.PathLike)):
        search = [Path(package_dirs)]
    elif package_dirs is not None:
        search = [Path(p) for p in package_dirs]
    search += [base, *base.parents]
    return named, search


def _resolve(filename: str, base: Path, roots: tuple[dict, list], meshdirs=()) -> tuple[Path | None, list]:
    """The mesh file ``filename`` names, or None, and the paths tried (relative names: from the
    URDF's folder, then from its ``<mujoco><compiler meshdir=...>``)."""
    named, search = roots
    if filename.startswith("package://"):
        pkg, _, rel = filename[len("package://"):].partition("/")
        tried = [named[pkg] / rel] if pkg in named else []
        for d in search:
            tried += [d / pkg / rel] + ([d / rel] if d.name == pkg else [])
    elif filename.startswith("file://"):
        tried = [Path(filename[len("file://"):])]
    else:
        p = Path(filename)
        tried = [p] if p.is_absolute() else [base / p] + [base / d / p for d in meshdirs]
    for p in tried:
        if p.is_file():
            return p.resolve(), tried
    return None, tried


def _resolve_meshes(root: ET.Element, base: Path, desc: str, roots, missing: str) -> list:
    """Drop ``<visual>``, point every collision mesh at its absolute path; notes for the warning."""
    keep_visual = _compiler_attr(root, "discardvisual") == "false"
    meshdirs = [d for d in (_compiler_attr(root, "meshdir"), _compiler_attr(root, "assetdir")) if d]
    dropped = []
    for link in root.iter("link"):
        for kind in ("visual", "collision"):
            for elem in list(link.findall(kind)):
                if kind == "visual" and not keep_visual:
                    link.remove(elem)
                    continue
                for mesh in elem.iter("mesh"):
                    name = mesh.get("filename", "")
                    path, tried = _resolve(name, base, roots, meshdirs)
                    if path is not None:
                        mesh.set("filename", str(path))
                    elif missing == "drop":
                        link.remove(elem)
                        dropped.append(f"{kind} of link {link.get('name')!r} ({name})")
                        break
                    else:
                        raise MJCFError(
                            f"from_urdf({desc}): the {kind} mesh {name!r} of link {link.get('name')!r} is not there "
                            f"(tried {', '.join(repr(str(p)) for p in tried[:4])}{', ...' if len(tried) > 4 else ''}). "
                            "Pass package_dirs={'<package>': '<folder>'} (for package:// URIs) or the folder the "
                            "meshes are in, or from_urdf(..., missing_meshes='drop') to drop that geometry (M, C "
                            "and g come from <inertial>; only plant='mjx' contacts need it)."
                        )
    if not dropped:
        return []
    return [f"{len(dropped)} collision/visual element(s) whose mesh file is missing were dropped "
            f"(M, C, g come from <inertial>; plant='mjx' has no contacts for them): {'; '.join(dropped)}"]


def _compiler_attr(root: ET.Element, name: str) -> str | None:
    for comp in root.findall("mujoco/compiler"):
        if comp.get(name) is not None:
            return comp.get(name)
    return None


def _add_compiler(root: ET.Element) -> None:
    """MuJoCo's URDF extension with netpbc's defaults; the URDF's own settings win."""
    ext = root.find("mujoco")
    if ext is None:
        ext = ET.SubElement(root, "mujoco")
    comp = ext.find("compiler")
    if comp is None:
        comp = ET.SubElement(ext, "compiler")
    for k, v in COMPILER_DEFAULTS.items():
        if _compiler_attr(root, k) is None:
            comp.set(k, v)
