"""CasADi -> C code generation, the C harness and compiling (issue: code generation)."""
