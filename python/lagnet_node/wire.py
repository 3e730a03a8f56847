"""lagnet's envelope bytes (docs/protocol.md, "Envelope bytes"), for a
node that opens its own ports: bincode 2's standard encoding (variable
length integers, little-endian floats) of

    magic [4 bytes] | version u16 | run u32 | seq u64 | sender str |
    stamp f64 | due f64 | hops u8 | body

where a body is its variant's tag (a varint) and its fields in order,
each a float64 or a list of float64 (length as a varint, then the
numbers); the open message is its type name and a list of (name, list)
pairs. Which tag and which fields each of lagnet's bodies has is in the
plan lagnet hands the node (``plan["envelope"]``), so this module holds no
copy of lagnet's schema.
"""

import struct

_F64 = struct.Struct("<d")


def put_varint(out, n):
    """Append unsigned ``n`` as bincode 2 writes it."""
    if n < 251:
        out.append(n)
    elif n < 1 << 16:
        out.append(251)
        out += n.to_bytes(2, "little")
    elif n < 1 << 32:
        out.append(252)
        out += n.to_bytes(4, "little")
    elif n < 1 << 64:
        out.append(253)
        out += n.to_bytes(8, "little")
    else:
        raise ValueError(f"{n} does not fit 64 bits")


def get_varint(b, at):
    """The unsigned integer at ``b[at:]`` and where it ends."""
    first = b[at]
    if first < 251:
        return first, at + 1
    width = {251: 2, 252: 4, 253: 8}.get(first)
    if width is None:
        raise ValueError(f"varint tag {first} at byte {at}")
    end = at + 1 + width
    if end > len(b):
        raise ValueError("cut short")
    return int.from_bytes(b[at + 1:end], "little"), end


def _put_str(out, s):
    raw = s.encode("utf-8")
    put_varint(out, len(raw))
    out += raw


def _get_str(b, at):
    n, at = get_varint(b, at)
    if at + n > len(b):
        raise ValueError("cut short")
    return b[at:at + n].decode("utf-8"), at + n


def _get_f64(b, at):
    if at + 8 > len(b):
        raise ValueError("cut short")
    return _F64.unpack_from(b, at)[0], at + 8


def _get_list(b, at):
    n, at = get_varint(b, at)
    end = at + 8 * n
    if end > len(b):
        raise ValueError("cut short")
    return list(struct.unpack_from(f"<{n}d", b, at)), end


def _put_list(out, xs):
    put_varint(out, len(xs))
    out += struct.pack(f"<{len(xs)}d", *xs)


class Codec:
    """Encodes and decodes envelopes with the schema of one run's plan."""

    def __init__(self, envelope):
        self.magic = envelope["magic"].encode("ascii")
        self.version = envelope["version"]
        self.fields_variant = envelope["fields_variant"]
        self.by_kind = {b["kind"]: b for b in envelope["bodies"]}
        self.by_variant = {b["variant"]: b for b in envelope["bodies"]}

    def encode(self, run, seq, sender, stamp, due, hops, kind, fields):
        """The bytes of one envelope; ``fields`` maps names to a float or a
        list of floats (all of the body's, for one of lagnet's kinds)."""
        out = bytearray(self.magic)
        put_varint(out, self.version)
        put_varint(out, run)
        put_varint(out, seq)
        _put_str(out, sender)
        out += _F64.pack(stamp)
        out += _F64.pack(due)
        out.append(hops)
        body = self.by_kind.get(kind)
        if body is None:
            # the open message: its type name, then (name, numbers) pairs
            put_varint(out, self.fields_variant)
            _put_str(out, kind)
            put_varint(out, len(fields))
            for name, xs in fields.items():
                _put_str(out, name)
                _put_list(out, xs if isinstance(xs, list) else [xs])
            return bytes(out)
        put_varint(out, body["variant"])
        for f in body["fields"]:
            x = fields[f["name"]]
            if f["scalar"]:
                out += _F64.pack(x if not isinstance(x, list) else x[0])
            else:
                _put_list(out, x if isinstance(x, list) else [x])
        return bytes(out)

    def decode(self, b):
        """One envelope as a dict (``fields`` maps names to lists of floats,
        a scalar a list of one), or ValueError saying why not."""
        if len(b) < 5 or b[:4] != self.magic:
            raise ValueError("not a lagnet envelope (bad magic)")
        version, at = get_varint(b, 4)
        if version != self.version:
            raise ValueError(f"schema version {version}, this run's is {self.version}")
        run, at = get_varint(b, at)
        seq, at = get_varint(b, at)
        sender, at = _get_str(b, at)
        stamp, at = _get_f64(b, at)
        due, at = _get_f64(b, at)
        if at >= len(b):
            raise ValueError("cut short")
        hops = b[at]
        at += 1
        variant, at = get_varint(b, at)
        fields = {}
        if variant == self.fields_variant:
            kind, at = _get_str(b, at)
            n, at = get_varint(b, at)
            for _ in range(n):
                name, at = _get_str(b, at)
                fields[name], at = _get_list(b, at)
        else:
            body = self.by_variant.get(variant)
            if body is None:
                raise ValueError(f"unknown body tag {variant}")
            kind = body["kind"]
            for f in body["fields"]:
                if f["scalar"]:
                    x, at = _get_f64(b, at)
                    fields[f["name"]] = [x]
                else:
                    fields[f["name"]], at = _get_list(b, at)
        if at != len(b):
            raise ValueError(f"{len(b) - at} bytes after the body")
        return {"run": run, "seq": seq, "sender": sender, "stamp": stamp, "due": due,
                "hops": hops, "kind": kind, "fields": fields}
