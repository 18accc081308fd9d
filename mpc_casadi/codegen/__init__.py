"""C code generation for embedded targets."""
