"""/process_frame's multipart/form-data parsing (the ``multipart`` library's push parser, strict, behind
``protocol.parse_form``): what Dexbotic's clients (requests/urllib3) send parses exactly; every malformed or
oversized body is a 4xx saying what is wrong (naming the part or field where it can), also through a real
server, which serves on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dexvla.serve.client import multipart
from dexvla.serve.protocol import Limits, RequestError, encode_image, parse_form, parse_process_frame
from dexvla.serve.scripted import ScriptedSpec

from .conftest import image, running
from .test_server import STATE, expected, form, post

CT = "multipart/form-data; boundary=b0undary"


def part(name: str, data: bytes, filename: str | None = None, ctype: str | None = None) -> bytes:
    disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
    head = f"Content-Disposition: {disp}\r\n" + (f"Content-Type: {ctype}\r\n" if ctype else "")
    return b"--b0undary\r\n" + head.encode() + b"\r\n" + data + b"\r\n"


def body(*parts: bytes, close: bytes = b"--b0undary--\r\n") -> bytes:
    return b"".join(parts) + close


def refused(data: bytes, ctype: str = CT, limits: Limits | None = None) -> RequestError:
    with pytest.raises(RequestError) as e:
        parse_form(data, ctype, limits or Limits())
    return e.value


def test_what_requests_sends_parses_exactly():
    requests = pytest.importorskip("requests")
    png = encode_image(image(8, 8))
    files = [("image", ("front.png", png, "image/png")), ("image", ("wrist.jpg", b"\xff\xd8jpeg", "image/jpeg")),
             ("image", png)]
    data = {"text": "pick up the cube", "states": "[0.5]", "episode_first_frame": "True"}
    req = requests.Request("POST", "http://x/process_frame", files=files, data=data).prepare()
    parts = parse_form(req.body, req.headers["Content-Type"], Limits())
    got = [(p.name, p.filename, p.content_type, p.data) for p in parts]
    assert got == [("text", None, "", b"pick up the cube"), ("states", None, "", b"[0.5]"),
                   ("episode_first_frame", None, "", b"True"), ("image", "front.png", "image/png", png),
                   ("image", "wrist.jpg", "image/jpeg", b"\xff\xd8jpeg"), ("image", "image", "", png)]


def test_framing_details():
    data = b"a preamble\r\n" + body(part("text", b"x\r\n--b0undar not a delimiter"),
                                      b"--b0undary\r\nContent-Disposition: form-data; name=plain\r\n\r\n\r\n",
                                      close=b"--b0undary--\r\nan epilogue")
    parts = parse_form(data, 'multipart/form-data; charset=utf-8; boundary="b0undary"', Limits())
    assert [(p.name, p.data) for p in parts] == [("text", b"x\r\n--b0undar not a delimiter"), ("plain", b"")]
    assert parse_form(body(close=b"--b0undary--"), CT, Limits()) == []
    # names and filenames are taken as browsers and urllib3 write them: '"' arrives as %22
    p = parse_form(body(part("image", b"1", filename="a%22b.png")), CT, Limits())[0]
    assert p.filename == 'a"b.png'
    p = parse_form(body(part("image", b"1", filename="x.png", ctype="Image/PNG; q=1")), CT, Limits())[0]
    assert (p.name, p.filename, p.content_type) == ("image", "x.png", "image/png")


MALFORMED = {
    "not multipart": (body(part("text", b"x")), "application/x-www-form-urlencoded", 415,
                      "multipart/form-data expected"),
    "no boundary": (body(part("text", b"x")), "multipart/form-data", 400, "lacks its boundary"),
    "empty boundary": (body(part("text", b"x")), "multipart/form-data; boundary=", 400, "lacks its boundary"),
    "unterminated quote": (body(part("text", b"x")), 'multipart/form-data; boundary="b0undary', 400,
                           "lacks its boundary"),
    "empty body": (b"", CT, 400, "truncated body?"),
    "another boundary": (body(part("text", b"x")).replace(b"b0undary", b"other"), CT, 400, "Boundary not found"),
    "truncated in a part's headers": (b"--b0undary\r\nContent-Disposition: form-da", CT, 400, "truncated body?"),
    "truncated in a part's content": (part("text", b"x") + b"--b0undary\r\nContent-Disposition: form-data; "
                                      b'name="image"; filename="a.png"\r\n\r\n\x89PNG...', CT, 400,
                                      "part 1 ('image'): Unexpected end of multipart stream"),
    "no closing delimiter": (part("text", b"x") + b"--b0undary", CT, 400, "part 0 ('text'): Unexpected end"),
    "junk after a delimiter": (part("text", b"x") + b"--b0undaryjunk\r\n", CT, 400,
                               "part 0 ('text'): Unexpected bytes after boundary"),
    "no Content-Disposition": (b"--b0undary\r\nContent-Type: text/plain\r\n\r\nx\r\n--b0undary--\r\n", CT, 400,
                               "Missing Content-Disposition"),
    "no headers": (b"--b0undary\r\n\r\nx\r\n--b0undary--\r\n", CT, 400, "Missing Content-Disposition"),
    "not form-data": (b"--b0undary\r\nContent-Disposition: attachment; name=x\r\n\r\nx\r\n--b0undary--\r\n", CT, 400,
                      "Wrong type"),
    "no name": (b'--b0undary\r\nContent-Disposition: form-data; filename="a"\r\n\r\nx\r\n--b0undary--\r\n', CT, 400,
                "Missing name"),
    "two dispositions": (b"--b0undary\r\nContent-Disposition: form-data; name=a\r\nContent-Disposition: form-data; "
                         b"name=b\r\n\r\nx\r\n--b0undary--\r\n", CT, 400, "part 0: two Content-Disposition"),
    "header line without a colon": (b"--b0undary\r\nContent-Disposition form-data\r\n\r\nx\r\n--b0undary--\r\n", CT,
                                    400, "Malformed segment header"),
    "bare LF in a part's headers": (b"--b0undary\r\nContent-Disposition: form-data; name=a\nX: 1", CT, 400,
                                    "Invalid line break"),
    "disposition not UTF-8": (b"--b0undary\r\nContent-Disposition: form-data; name=\xff\r\n\r\nx\r\n--b0undary--\r\n",
                              CT, 400, "failed to decode"),
    "header folding": (b"--b0undary\r\nContent-Disposition: form-data;\r\n name=a\r\n\r\nx\r\n--b0undary--\r\n", CT,
                       400, "continuation"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_bodies_are_refused(case):
    data, ctype, status, message = MALFORMED[case]
    e = refused(data, ctype)
    assert e.status == status and message in e.message, e.message


def test_part_limits():
    e = refused(body(*[part("x", b"1")] * 5), limits=Limits(max_form_parts=4))
    assert e.status == 413 and "more than 4 parts" in e.message
    e = refused(b"--b0undary\r\nX-Pad: " + b"a" * 9000 + b"\r\n\r\n")
    assert e.status == 413 and "header length exceeded" in e.message
    many = b"".join(b"X-%d: 1\r\n" % i for i in range(9))
    e = refused(b"--b0undary\r\n" + many + b"Content-Disposition: form-data; name=a\r\n\r\nx\r\n--b0undary--\r\n")
    assert e.status == 413 and "header count exceeded" in e.message


def frame_body(*extra: bytes, text: bytes | None = b"pick", images: int = 1) -> bytes:
    parts = [part("text", text)] if text is not None else []
    parts += [part("states", json.dumps(STATE).encode()), *extra]
    parts += [part("image", encode_image(image(4, 4)), filename=f"{i}.png", ctype="image/png") for i in range(images)]
    return body(*parts)


FIELD_FAULTS = {
    "text twice": (frame_body(part("text", b"again")), 400, "field 'text' is given twice"),
    "states twice": (frame_body(part("states", b"[1]")), 400, "field 'states' is given twice"),
    "flag twice": (frame_body(part("episode_first_frame", b"True"), part("episode_first_frame", b"True")), 400,
                   "'episode_first_frame' is given twice"),
    "huge text": (frame_body(text=b"a" * 70_000), 413, "field 'text' of 70000 bytes exceeds the limit"),
    "huge unknown field": (frame_body(part("notes", b"n" * 70_000)), 413, "field 'notes' of 70000 bytes"),
    "text not UTF-8": (frame_body(text=b"\xff\xfe"), 400, "field 'text': not UTF-8"),
    "too many images": (frame_body(images=9), 413, "9 images exceed the limit of 8"),
    "too many parts": (frame_body(*[part("x", b"1")] * 40), 413, "more than 32 parts"),
}


@pytest.mark.parametrize("case", sorted(FIELD_FAULTS))
def test_form_field_faults(case):
    data, status, message = FIELD_FAULTS[case]
    with pytest.raises(RequestError) as e:
        parse_process_frame(data, CT, Limits())
    assert e.value.status == status and message in e.value.message, e.value.message


def test_unknown_fields_are_ignored():
    req = parse_process_frame(frame_body(part("temperature", b"0.5")), CT, Limits())
    assert req.prompt == "pick" and len(req.images) == 1 and req.reset is False
    np.testing.assert_allclose(req.state, STATE)


THROUGH_THE_SERVER = {
    "no boundary": (form()[0], "multipart/form-data", 400, "lacks its boundary"),
    "truncated part": (form()[0][:300], CT, 400, "truncated body?"),
    "no closing delimiter": (form()[0][:-4], CT, 400, "Unexpected end of multipart stream"),
    "duplicate field": form(extra=[("text", None, b"again")]) + (400, "given twice"),
    "huge field": form(extra=[("notes", None, b"n" * 100_000)]) + (413, "exceeds the limit"),
    "huge image part": form(images=(b"\x89PNG" + bytes(3_000_000), None)) + (413, "exceeds the limit"),
}


@pytest.mark.parametrize("case", sorted(THROUGH_THE_SERVER))
def test_malformed_forms_through_a_server(case):
    data, ctype, status, message = THROUGH_THE_SERVER[case]
    with running(ScriptedSpec(cameras=["front", "wrist"], gripper_dims=[3]),
                 limits=Limits(max_request_bytes=2_000_000)) as server:
        got, out = post(server, "/process_frame", data, ctype)
        assert got == status and message in out["error"], out
        got, out = post(server, "/process_frame", *form())
        assert got == 200
        np.testing.assert_allclose(out["response"], expected(STATE), atol=1e-7)


def test_client_multipart_builder_round_trips():
    data = multipart([("text", None, b"t"), ("image", "a.png", b"\x89PNG")], "xyz")
    parts = parse_form(data, "multipart/form-data; boundary=xyz", Limits())
    assert [(p.name, p.filename, p.content_type, p.data) for p in parts] == \
        [("text", None, "", b"t"), ("image", "a.png", "image/png", b"\x89PNG")]
