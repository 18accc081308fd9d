"""C code generation for embedded targets: generate, build and load the MPC step in C."""

from .build import (
    CORTEX_M4_FLAGS,
    SANITIZE_FLAGS,
    STRICT_FLAGS,
    arm_size,
    arm_size_objects,
    arm_toolchain_available,
    build_cortex_m4,
    build_executable,
    build_shared,
    compile_objects,
    parse_trace_output,
    run_qemu,
    write_trace_file,
    write_trace_source,
)
from .compiled import CompiledController
from .generator import PRECISIONS, VARIANTS, CodegenResult, generate

__all__ = [
    "CORTEX_M4_FLAGS",
    "PRECISIONS",
    "SANITIZE_FLAGS",
    "STRICT_FLAGS",
    "VARIANTS",
    "CodegenResult",
    "CompiledController",
    "arm_size",
    "arm_size_objects",
    "arm_toolchain_available",
    "build_cortex_m4",
    "build_executable",
    "build_shared",
    "compile_objects",
    "generate",
    "parse_trace_output",
    "run_qemu",
    "write_trace_file",
    "write_trace_source",
]
