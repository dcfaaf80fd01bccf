/* The extension's Python face: an empty module, so that the shared library is
 * an ordinary importable extension (found, built and installed by setuptools
 * like any other). The kernels themselves are called through ctypes. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

static struct PyModuleDef kernels_module = {
    PyModuleDef_HEAD_INIT, "_kernels",
    "mcube's compiled kernels; loaded with ctypes by mcube.native.", -1, NULL,
};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&kernels_module); }
