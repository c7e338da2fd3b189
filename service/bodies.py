"""POST /grasp's body -> (image bytes, validated fields), from multipart or JSON.

The media type decides the parser (anything else is 415). Multipart is parsed in memory
with python-multipart's streaming parser rather than Starlette's form parser, which spools
uploads above 1 MiB to temporary files: here no part of a request reaches the file system,
and the body is already bounded by ``LLGD_MAX_UPLOAD_BYTES`` (see ``middleware.Gate``).
Every problem with a field is a 422 ``invalid_field`` whose message names the field and
says what it takes.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
from typing import Any

from pydantic import ValidationError
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

from .errors import ApiError
from .schemas import MAX_STEPS, GraspFields, GraspJSON

MAX_PARTS = 16  # image + 5 fields, with room; more is not a grasp request
_INTEGER = re.compile(r"^[+-]?[0-9]+(?:\.0*)?$")  # 3, 3.0 and 3. (a zero fraction, as in JSON)
_MAX_DIGITS = 40  # past 2^63 with room; a longer number is out of range without parsing it
_INT_FIELDS = ("steps", "num_grasps", "seed")
_HINTS = {
    "prompt": "send a prompt of 1-1000 characters, e.g. 'grasp the red mug by its handle'",
    "steps": f"send steps as an integer: 1-{MAX_STEPS['consistency']} for sampler=consistency, 1-{MAX_STEPS['ode']} for sampler=ode",
    "num_grasps": "send num_grasps as an integer 1-64",
    "seed": "send seed as an integer 0 <= seed < 2^63, or leave it out to have one drawn",
    "sampler": "send sampler=consistency (default) or sampler=ode",
    "image": "send the image as a file part named 'image' (multipart) or as base64 in 'image' (JSON)",
}
TAKES = ("send multipart/form-data (an 'image' file part and a 'prompt' field) or application/json "
         "({\"image\": \"<base64>\", \"prompt\": \"...\"})")


def invalid(message: str) -> ApiError:
    return ApiError("invalid_field", message)


def _validation_message(exc: ValidationError) -> str:
    parts = []
    for e in exc.errors(include_url=False):
        field = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            parts.append(f"unknown field {field!r}: the fields are image, prompt, steps, num_grasps, seed, sampler")
        elif e["type"] == "missing":
            parts.append(f"{field} is required; {_HINTS.get(field, '')}")
        elif field:
            parts.append(f"{field}: {msg}; {_HINTS.get(field, '')}".rstrip("; "))
        else:
            parts.append(msg)
    return "; ".join(parts)


def validate_fields(raw: dict[str, Any]) -> GraspFields:
    try:
        return GraspFields.model_validate(raw)
    except ValidationError as exc:
        raise invalid(_validation_message(exc)) from None


def read_grasp_body(content_type: str | None, body: bytes) -> tuple[bytes, GraspFields]:
    media, params = parse_options_header(content_type or "")
    media = media.decode("latin-1").lower()
    if media == "multipart/form-data":
        return _multipart(body, params.get(b"boundary"))
    if media == "application/json" or (media.startswith("application/") and media.endswith("+json")):
        return _json(body)
    shown = media or "none"
    raise ApiError("unsupported_media_type", f"the body's Content-Type is {shown!r}; {TAKES}")


# --- multipart ---------------------------------------------------------------------------


def _multipart(body: bytes, boundary: bytes | None) -> tuple[bytes, GraspFields]:
    if not boundary:
        raise invalid("the multipart body has no boundary in its Content-Type; let your HTTP client build the "
                      "multipart body (curl -F image=@photo.jpg -F prompt=...)")
    parts: list[dict[str, Any]] = []
    header: dict[str, bytes] = {"field": b"", "value": b""}
    done = {"end": False}

    def on_part_begin() -> None:
        if len(parts) >= MAX_PARTS:
            raise invalid(f"the multipart body has more than {MAX_PARTS} parts; send image, prompt and the optional fields once each")
        parts.append({"headers": {}, "data": bytearray()})

    def on_header_field(data: bytes, start: int, end: int) -> None:
        header["field"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        header["value"] += data[start:end]

    def on_header_end() -> None:
        parts[-1]["headers"][header["field"].lower()] = header["value"]
        header["field"], header["value"] = b"", b""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        parts[-1]["data"] += data[start:end]

    def on_end() -> None:
        done["end"] = True

    callbacks = dict(on_part_begin=on_part_begin, on_header_field=on_header_field, on_header_value=on_header_value,
                     on_header_end=on_header_end, on_part_data=on_part_data, on_end=on_end)
    try:
        parser = MultipartParser(boundary, callbacks)  # type: ignore[arg-type]
        parser.write(body)
        parser.finalize()
    except FormParserError as exc:
        raise invalid(f"the multipart body is malformed ({exc}); {TAKES}") from None
    if not done["end"]:
        raise invalid(f"the multipart body is truncated or malformed (no closing boundary); {TAKES}")

    image: bytes | None = None
    raw: dict[str, Any] = {}
    for part in parts:
        _, options = parse_options_header(part["headers"].get(b"content-disposition", b""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        if not name:
            raise invalid("a multipart part has no name; name the parts image, prompt, steps, num_grasps, seed, sampler")
        if name == "image":
            if image is not None:
                raise invalid("the body has two images; send exactly one part named 'image'")
            image = bytes(part["data"])
            continue
        if name in raw:
            raise invalid(f"the field {name!r} is sent twice; send it once")
        if name not in GraspFields.model_fields:  # before decoding it: a misnamed file part is no UTF-8 error
            hint = "; send the image in a part named 'image'" if b"filename" in options else ""
            raise invalid(f"unknown field {name!r}: the fields are image, prompt, steps, num_grasps, seed, "
                          f"sampler{hint}")
        try:
            raw[name] = part["data"].decode("utf-8")
        except UnicodeDecodeError:
            raise invalid(f"the field {name!r} is not UTF-8 text; send text fields in UTF-8") from None
    if image is None:
        raise invalid(f"image is required; {_HINTS['image']}")
    return image, validate_fields(_form_types(raw))


def _form_types(raw: dict[str, Any]) -> dict[str, Any]:
    """Form fields are text: integers are parsed here, as JSON Schema's ``integer`` reads a
    number ('3' and '3.0' yes, '3.5' or 'three' no), and an empty optional field counts as
    absent, as HTML forms send them."""
    out = dict(raw)
    for name in _INT_FIELDS:
        if name not in out:
            continue
        text = out[name].strip()
        if text == "":
            del out[name]
        elif not _INTEGER.match(text):
            shown = text if len(text) <= 40 else text[:40] + "..."
            raise invalid(f"{name}: {shown!r} is not an integer (a whole number); {_HINTS[name]}")
        elif len(whole := text.split(".")[0]) > _MAX_DIGITS:  # raw length: int() refuses over 4300 digits, zeros included
            raise invalid(f"{name}: an integer of {len(whole)} digits is out of range; {_HINTS[name]}")
        else:
            out[name] = int(whole)
    if "sampler" in out:
        out["sampler"] = out["sampler"].strip() or "consistency"
    return out


# --- JSON --------------------------------------------------------------------------------


def _json(body: bytes) -> tuple[bytes, GraspFields]:
    try:
        raw = json.loads(body)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, bad UTF-8, a 10,000-digit number
        raise invalid(f"the body is not valid JSON ({str(exc)[:200]}); {TAKES}") from None
    if not isinstance(raw, dict):
        raise invalid(f"the JSON body must be an object; {TAKES}")
    try:
        request = GraspJSON.model_validate(raw)
    except ValidationError as exc:
        raise invalid(_validation_message(exc)) from None
    return _base64(request.image), GraspFields.model_validate(request.model_dump(exclude={"image"}))


def _base64(text: str) -> bytes:
    if text.startswith("data:"):  # a data URL: data:image/png;base64,....
        _, sep, text = text.partition(",")
        if not sep:
            raise invalid("image is a data: URL without a comma; send plain base64 or data:<type>;base64,<data>")
    compact = "".join(text.split())  # line breaks, as `base64` wraps its output
    try:
        return base64.b64decode(compact, validate=True)
    except (binascii.Error, ValueError):
        try:  # the URL-safe alphabet (- and _) is common too
            return base64.b64decode(compact, altchars=b"-_", validate=True)
        except (binascii.Error, ValueError):
            raise invalid("image is not valid base64; send the image file's bytes base64-encoded") from None
