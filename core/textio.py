"""The one reader of the text files users write: query lists, image and name lists, split files, list datasets,
rig and motion lists, results. UTF-8, with a byte-order mark dropped (Windows editors write one, and it would
otherwise stick to the first name); any other encoding is one error naming the file."""

from __future__ import annotations

import codecs
import os
from pathlib import Path

from imloc.core.errors import ImlocError, InputError

# longest first: the UTF-32 LE mark starts with the UTF-16 LE one
_OTHER_BOMS = ((codecs.BOM_UTF32_LE, "UTF-32"), (codecs.BOM_UTF32_BE, "UTF-32"),
               (codecs.BOM_UTF16_LE, "UTF-16"), (codecs.BOM_UTF16_BE, "UTF-16"))


def read_text(path: str | os.PathLike, what: str = "file", error: type[ImlocError] = InputError) -> str:
    """The text of `path` decoded as UTF-8 (BOM dropped); `error` ("{what} {path} ...") when it is missing, a
    folder, unreadable or not UTF-8 text."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{what} {path} not found") from None
    except IsADirectoryError:
        raise error(f"{what} {path} is a folder, not a text file") from None
    except OSError as e:
        raise error(f"cannot read {what} {path}: {e.strerror or e}") from None
    for bom, name in _OTHER_BOMS:
        if data.startswith(bom):
            raise error(f"{what} {path} is {name} text; save it as UTF-8")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise error(f"{what} {path} is not UTF-8 text (byte {e.start} is 0x{data[e.start]:02x}); "
                    "save it as UTF-8") from None
    if "\x00" in text:  # UTF-16 without a byte-order mark decodes as UTF-8 with NULs between the letters
        raise error(f"{what} {path} holds NUL bytes: not a text file (UTF-16 without a byte-order mark?); "
                    "save it as UTF-8")
    return text
