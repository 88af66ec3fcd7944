// The op library. Importing the Python module dcvsm_ext._C loads this shared object, whose static
// initialisers register every schema (csrc/<op>.cpp) and kernel (cpu/, cuda/) with the dispatcher.
#include <Python.h>
#include <torch/library.h>

extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", "dcvsm_ext kernels", -1, nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(dcvsm_ext, m) {
  // Schemas are defined next to each op, in csrc/<op>.cpp (TORCH_LIBRARY_FRAGMENT).
}
