"""The Python stubs of proto/rci/v1, compiled at run time with grpcio-tools (so the examples
need no generated files in the repository)."""

import importlib
import os
import sys
import tempfile

PROTO_ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "proto"))


def load(*modules):
    """Compile every proto into a temp dir and import `rci.v1.<module>` for each name given
    (e.g. "policy_pb2", "policy_pb2_grpc")."""
    import grpc_tools
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="rci-stubs-")
    files = [os.path.join("rci", "v1", f) for f in sorted(os.listdir(os.path.join(PROTO_ROOT, "rci", "v1")))]
    include = os.path.join(os.path.dirname(grpc_tools.__file__), "_proto")
    args = ["protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={out}", f"--grpc_python_out={out}", *files]
    if protoc.main(args) != 0:
        sys.exit("protoc failed")
    sys.path.insert(0, out)
    return tuple(importlib.import_module(f"rci.v1.{m}") for m in modules)
