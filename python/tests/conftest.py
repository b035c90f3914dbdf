import sys
from pathlib import Path

# `batnet.labels`, `batnet.metrics` and `batnet.data` are torch-free and used by these tests.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
