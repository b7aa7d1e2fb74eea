// The op schema of distancenet_ops, declared once. Each backend file registers only its own dispatch key
// (csrc/cpu/correlation.cpp: CPU, csrc/cuda/correlation.cu: CUDA); autograd and fake (meta) kernels are added
// from Python (distancenet_ops/correlation.py). Importing distancenet_ops._C runs these registrations.
#include <Python.h>
#include <torch/library.h>

#include <string>

#ifndef DISTANCENET_OPS_CUDA_ARCHS
#define DISTANCENET_OPS_CUDA_ARCHS ""
#endif

TORCH_LIBRARY(distancenet_ops, m) {
  // out[b, (p+R)*D + (o+R), y, x] = 1/(k*k*C) * sum_{c,j,i} f1p[b,c,y*s1+d+j,x*s1+d+i] *
  //                                                        f2p[b,c,y*s1+d+j+p*s2,x*s1+d+i+o*s2]
  m.def(
      "correlation(Tensor input1, Tensor input2, int kernel_size, int max_displacement, int stride1, "
      "int stride2, int padding) -> Tensor");
  m.def(
      "correlation_backward(Tensor grad_output, Tensor input1, Tensor input2, int kernel_size, "
      "int max_displacement, int stride1, int stride2, int padding) -> (Tensor, Tensor)");
}

namespace {

// What this binary was built with, so `python -m distancenet_ops.info` can report it even when it disagrees with
// the torch that is running.
PyObject* build_info(PyObject*, PyObject*) {
#ifdef DISTANCENET_OPS_WITH_CUDA
  const bool with_cuda = true;
#else
  const bool with_cuda = false;
#endif
  return Py_BuildValue(
      "{s:s,s:O,s:s,s:s}",
      "compiler", __VERSION__,
      "with_cuda", with_cuda ? Py_True : Py_False,
      "cuda_archs", DISTANCENET_OPS_CUDA_ARCHS,
      "cxx_abi", std::to_string(_GLIBCXX_USE_CXX11_ABI).c_str());
}

PyMethodDef methods[] = {
    {"build_info", build_info, METH_NOARGS, "Compiler and CUDA configuration of this build."},
    {nullptr, nullptr, 0, nullptr},
};

PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, methods};

}  // namespace

extern "C" PyMODINIT_FUNC PyInit__C(void) {
  return PyModule_Create(&module_def);
}
