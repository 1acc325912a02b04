"""What the script tests share: a script runner and a safetensors writer. Standard library only."""
import json
import struct
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def script(name):
    """A function running scripts/<name> with the given arguments, capturing its output as text."""
    path = ROOT / "scripts" / name
    return lambda *args: subprocess.run([sys.executable, str(path), *args], capture_output=True, text=True)


def safetensors(tensors):
    """A safetensors file holding F32 tensors {name: (shape, [values])}."""
    header, blob = {}, b""
    for name, (shape, values) in tensors.items():
        raw = struct.pack(f"<{len(values)}f", *values)
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [len(blob), len(blob) + len(raw)]}
        blob += raw
    text = json.dumps(header).encode()
    return struct.pack("<Q", len(text)) + text + blob
