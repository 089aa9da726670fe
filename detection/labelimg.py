"""Pascal VOC annotations exactly as LabelImg 1.8.6 writes and reads them.

LabelImg writes tab-indented XML with no declaration: ``folder`` (the folder's name),
``filename``, ``path`` (absolute), ``source/database`` = Unknown, ``size`` (width, height, depth),
``segmented`` 0, and per object ``name``, ``pose`` Unspecified, ``truncated``, ``difficult`` and an
integer ``bndbox``; ``verified="yes"`` on the root once a person has verified the file. Its reader
accepts float coordinates (``int(float(x))``); so does ours. User files are parsed with ``defusedxml``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import defusedxml.ElementTree as SafeElementTree
from defusedxml import DefusedXmlException


class AnnotationError(ValueError):
    """A LabelImg file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class BoxAnnotation:
    """One object: class name and pixel box (xmin, ymin, xmax, ymax) as LabelImg writes it: the
    canvas positions of the drawn corners truncated to integers, xmin and ymin raised to at least 1."""

    name: str
    xmin: int
    ymin: int
    xmax: int
    ymax: int
    difficult: bool = False
    truncated: bool = False

    @property
    def xyxy(self) -> tuple[int, int, int, int]:
        return self.xmin, self.ymin, self.xmax, self.ymax


@dataclass(frozen=True)
class ImageAnnotation:
    """One LabelImg XML file."""

    filename: str
    width: int
    height: int
    depth: int = 3
    objects: tuple[BoxAnnotation, ...] = ()
    verified: bool = False
    folder: str = ""
    path: str = ""


def to_xml(annotation: ImageAnnotation) -> str:
    """The XML text LabelImg would write for ``annotation`` (tabs, no declaration)."""
    root = ElementTree.Element("annotation", {"verified": "yes"} if annotation.verified else {})
    _child(root, "folder", annotation.folder)
    _child(root, "filename", annotation.filename)
    _child(root, "path", annotation.path)
    _child(_child(root, "source"), "database", "Unknown")
    size = _child(root, "size")
    for tag, value in (("width", annotation.width), ("height", annotation.height), ("depth", annotation.depth)):
        _child(size, tag, str(value))
    _child(root, "segmented", "0")
    for box in annotation.objects:
        element = _child(root, "object")
        _child(element, "name", box.name)
        _child(element, "pose", "Unspecified")
        _child(element, "truncated", str(int(box.truncated)))
        _child(element, "difficult", str(int(box.difficult)))
        bndbox = _child(element, "bndbox")
        for tag, value in zip(("xmin", "ymin", "xmax", "ymax"), box.xyxy):
            _child(bndbox, tag, str(int(value)))
    ElementTree.indent(root, space="\t")
    return ElementTree.tostring(root, encoding="unicode") + "\n"


def _child(parent: ElementTree.Element, tag: str, text: str | None = None) -> ElementTree.Element:
    element = ElementTree.SubElement(parent, tag)
    if text is not None:
        element.text = text
    return element


def read_xml(path: Path) -> ImageAnnotation:
    """Parse a LabelImg file; :class:`AnnotationError` names the file and the field at fault."""
    path = Path(path)
    try:
        root = SafeElementTree.parse(path).getroot()
    except ElementTree.ParseError as error:
        raise AnnotationError(f"{path}: malformed XML ({error})") from error
    except DefusedXmlException as error:  # LabelImg writes none: such a file is hostile or foreign
        raise AnnotationError(f"{path}: refused, it declares entities or external references ({error!r})") from error
    except (ValueError, LookupError) as error:  # expat's refusal of a multi-byte or unknown declared encoding
        raise AnnotationError(f"{path}: cannot decode its declared encoding ({error}); save it as UTF-8") from error
    except OSError as error:
        raise AnnotationError(f"{path}: cannot read ({error})") from error
    if root.tag != "annotation":
        raise AnnotationError(f"{path}: root element is <{root.tag}>, expected <annotation>")
    filename = _text(root, "filename", path)
    size = root.find("size")
    if size is None:
        raise AnnotationError(f"{path}: missing <size>")
    width, height = _number(size, "width", path), _number(size, "height", path)
    # LabelImg always writes <depth>; other tools leave it out or empty, which means RGB.
    depth = _number(size, "depth", path) if (size.findtext("depth") or "").strip() else 3
    objects = []
    for index, element in enumerate(root.findall("object")):
        where = f"{path}: object {index + 1}"
        name = _text(element, "name", where).strip()
        bndbox = element.find("bndbox")
        if bndbox is None:
            raise AnnotationError(f"{where} ({name}): missing <bndbox>")
        xmin, ymin, xmax, ymax = (_number(bndbox, tag, f"{where} ({name})")
                                  for tag in ("xmin", "ymin", "xmax", "ymax"))
        objects.append(BoxAnnotation(name, xmin, ymin, xmax, ymax,
                                     difficult=_flag(element, "difficult", f"{where} ({name})"),
                                     truncated=_flag(element, "truncated", f"{where} ({name})")))
    return ImageAnnotation(
        filename=filename, width=width, height=height, depth=depth, objects=tuple(objects),
        verified=root.get("verified") == "yes", folder=(root.findtext("folder") or ""),
        path=(root.findtext("path") or ""),
    )


def _text(element: ElementTree.Element, tag: str, where: object) -> str:
    text = element.findtext(tag)
    if text is None or not text.strip():
        raise AnnotationError(f"{where}: missing <{tag}>")
    return text


def _number(element: ElementTree.Element, tag: str, where: object) -> int:
    text = _text(element, tag, where)
    try:
        return int(float(text))  # LabelImg's own reader accepts "12.7"
    except (ValueError, OverflowError) as error:  # "RGB", "nan" (ValueError) or "inf" (OverflowError)
        raise AnnotationError(f"{where}: <{tag}> is {text!r}, not a finite number") from error


def _flag(element: ElementTree.Element, tag: str, where: object) -> bool:
    """LabelImg's 0/1 flags; absent or empty means 0, and "true"/"false" (other tools) are understood."""
    text = (element.findtext(tag) or "").strip()
    if text.lower() in ("", "0", "false"):
        return False
    if text.lower() in ("1", "true"):
        return True
    raise AnnotationError(f"{where}: <{tag}> is {text!r}, expected 0 or 1")
