"""A zip's end record is read before zipfile parses the central directory: too many declared entries, or a
directory longer than the accepted entries can fill, are refused without zipfile ever opening the file."""

from __future__ import annotations

import struct
import zipfile

import pytest

from xrl_core.explain import uploads
from xrl_core.explain.uploads import ArchiveError, check_end_record, extract_zip


def many_entries(path, n: int) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for i in range(n):
            zf.writestr(f"d/{i}", b"")


def never_parsed(monkeypatch):
    monkeypatch.setattr(zipfile, "ZipFile", lambda *a, **k: pytest.fail("zipfile parsed the directory"))


def test_too_many_declared_entries_are_refused_before_zipfile_opens_the_file(tmp_path, monkeypatch):
    path = tmp_path / "many.zip"
    many_entries(path, 30)
    never_parsed(monkeypatch)
    with pytest.raises(ArchiveError, match="declares 30 entries, more than the 10 accepted"):
        extract_zip(path, tmp_path / "out", "many.zip", max_files=10)
    assert not (tmp_path / "out").exists()


def test_a_count_that_lies_is_caught_by_the_directory_length(tmp_path, monkeypatch):
    path = tmp_path / "lying.zip"
    many_entries(path, 50)
    data = bytearray(path.read_bytes())
    end = data.rfind(b"PK\x05\x06")
    data[end + 8:end + 12] = struct.pack("<HH", 1, 1)  # this disk's and the total count: 1
    path.write_bytes(bytes(data))
    monkeypatch.setattr(uploads, "ZIP_MAX_CD_BYTES_PER_ENTRY", 16)  # 10 entries may fill 160 bytes
    never_parsed(monkeypatch)
    with pytest.raises(ArchiveError, match="-byte directory of entries, more than 10 entries can need"):
        check_end_record(path, "lying.zip", max_files=10)


def test_zip64_counts_are_read_from_the_zip64_end_record(tmp_path):
    path = tmp_path / "z64.zip"
    many_entries(path, 0x10000)  # one past what the classic end record can count: zipfile writes zip64
    assert struct.unpack("<H", path.read_bytes()[-12:-10])[0] == 0xFFFF
    with pytest.raises(ArchiveError, match="declares 65536 entries"):
        check_end_record(path, "z64.zip")


def test_an_ordinary_zip_and_a_file_without_an_end_record_pass_to_their_readers(tmp_path):
    ok = tmp_path / "ok.zip"
    many_entries(ok, 5)
    check_end_record(ok, max_files=5)
    other = tmp_path / "x.zip"
    other.write_bytes(b"not a zip at all")
    check_end_record(other)  # the reader that opens it says what is wrong
