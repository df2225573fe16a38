#!/usr/bin/env python3
"""Runs ../shared/tools/check_mcap.py unchanged, with one fix to the PyPI `mcap` package it uses.

The checker verifies every attachment's CRC (`r.crc`), but `mcap.records.Attachment.read` in
every released version of the package (checked 1.0.2 to 1.6.0) reads the CRC and throws it away,
so the checker fails with AttributeError on any file that has attachments. This keeps the CRC
the reader reads on the record, so the checker's own comparison runs.

The checker is the workplace's `shared/tools/check_mcap.py` beside the repository when it is
there (or $DEXFLOW_CHECK_MCAP), else `tools/python/check_mcap.py`, a byte-identical copy kept in the
repository for clones that have no `shared/` beside them (a test compares the two).

usage: run_check_mcap.py FILE.mcap    (exit status and output are the checker's)
"""
import os
import runpy
import sys

from mcap import records
from mcap.data_stream import ReadDataStream

HERE = os.path.dirname(os.path.abspath(__file__))
CANDIDATES = [
    os.path.normpath(os.path.join(HERE, "..", "..", "..", "shared", "tools", "check_mcap.py")),
    "/work/shared/tools/check_mcap.py",
    os.path.join(HERE, "check_mcap.py"),
]


def _read(stream: ReadDataStream):
    log_time = stream.read8()
    create_time = stream.read8()
    name = stream.read_prefixed_string()
    media_type = stream.read_prefixed_string()
    data = stream.read(stream.read8())
    a = records.Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data)
    a.crc = stream.read4()
    return a


records.Attachment.read = staticmethod(_read)

if __name__ == "__main__":
    checker = os.environ.get("DEXFLOW_CHECK_MCAP") or next(p for p in CANDIDATES if os.path.isfile(p))
    sys.argv = [checker] + sys.argv[1:]
    runpy.run_path(checker, run_name="__main__")
