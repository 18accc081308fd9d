"""C code generation for embedded targets: generate, build and load the MPC step in C."""

from mpc_casadi.codegen.build import (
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
from mpc_casadi.codegen.casadi_export import casadi_step
from mpc_casadi.codegen.compiled import CompiledController
from mpc_casadi.codegen.generator import PRECISIONS, VARIANTS, CodegenResult, generate
from mpc_casadi.codegen.nmpc_bundle import build_nmpc_harness, write_nmpc_bundle
from mpc_casadi.codegen.nmpc_runtime import CompiledNMPC, compile_nmpc
from mpc_casadi.codegen.runtime import CompiledRuntime, compile_controller

__all__ = [
    "CORTEX_M4_FLAGS",
    "PRECISIONS",
    "SANITIZE_FLAGS",
    "STRICT_FLAGS",
    "VARIANTS",
    "CodegenResult",
    "CompiledController",
    "CompiledNMPC",
    "CompiledRuntime",
    "arm_size",
    "arm_size_objects",
    "arm_toolchain_available",
    "build_cortex_m4",
    "build_executable",
    "build_nmpc_harness",
    "build_shared",
    "casadi_step",
    "compile_controller",
    "compile_nmpc",
    "compile_objects",
    "generate",
    "parse_trace_output",
    "run_qemu",
    "write_nmpc_bundle",
    "write_trace_file",
    "write_trace_source",
]
