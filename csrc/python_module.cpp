// The Python module nbf_ext._C. Importing it loads this shared library, whose static
// initializers register the torch.ops.nbf.* ops; the module itself exports nothing. It includes
// only Python.h, so it compiles in a second.
#include <Python.h>

static struct PyModuleDef nbf_module = {PyModuleDef_HEAD_INIT, "_C", "nbf_ext compiled ops (torch.ops.nbf)", -1,
                                        nullptr};

PyMODINIT_FUNC PyInit__C(void) { return PyModule_Create(&nbf_module); }
