// The op schema of distancenet_ops, declared once, and its autograd. Each backend file registers only its own
// dispatch key (csrc/cpu/correlation.cpp: CPU, csrc/cuda/correlation.cu: CUDA); the fake (meta) kernels are added
// from Python (distancenet_ops/correlation.py). Importing distancenet_ops._C runs these registrations.
#include <Python.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <string>
#include <tuple>
#include <vector>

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

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

// The op's autograd in C++ rather than through torch.library.register_autograd (which the triton backend's op
// uses): the same formula, without the Python of torch.library's autograd layer, which costs a call more host
// time than a small shape's kernels take (on the H200's host, ~300-500 us for a forward and backward of the cuda
// op against ~80 us for the two ops themselves; notes v3.21). Both passes go through the dispatcher, so
// torch.compile traces the forward and backward ops as it traced them before.
class CorrelationFunction : public torch::autograd::Function<CorrelationFunction> {
 public:
  static at::Tensor forward(AutogradContext* ctx, const at::Tensor& input1, const at::Tensor& input2,
                            int64_t kernel_size, int64_t max_displacement, int64_t stride1, int64_t stride2,
                            int64_t padding) {
    static const auto op =
        c10::Dispatcher::singleton()
            .findSchemaOrThrow("distancenet_ops::correlation", "")
            .typed<at::Tensor(const at::Tensor&, const at::Tensor&, int64_t, int64_t, int64_t, int64_t, int64_t)>();
    ctx->save_for_backward({input1, input2});
    ctx->saved_data["params"] = std::vector<int64_t>{kernel_size, max_displacement, stride1, stride2, padding};
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    return op.call(input1, input2, kernel_size, max_displacement, stride1, stride2, padding);
  }

  // grad_outputs[0] is never undefined here: the Function materializes a missing gradient as zeros (its default)
  static variable_list backward(AutogradContext* ctx, variable_list grad_outputs) {
    static const auto op =
        c10::Dispatcher::singleton()
            .findSchemaOrThrow("distancenet_ops::correlation_backward", "")
            .typed<std::tuple<at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                                      int64_t, int64_t, int64_t, int64_t, int64_t)>();
    const variable_list inputs = ctx->get_saved_variables();
    const std::vector<int64_t> p = ctx->saved_data["params"].toIntVector();
    auto [grad1, grad2] = op.call(grad_outputs[0], inputs[0], inputs[1], p[0], p[1], p[2], p[3], p[4]);
    // no gradient for the five integer parameters
    return {grad1, grad2, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

at::Tensor correlation_autograd(const at::Tensor& input1, const at::Tensor& input2, int64_t kernel_size,
                                int64_t max_displacement, int64_t stride1, int64_t stride2, int64_t padding) {
  return CorrelationFunction::apply(input1, input2, kernel_size, max_displacement, stride1, stride2, padding);
}

}  // namespace

TORCH_LIBRARY_IMPL(distancenet_ops, Autograd, m) {
  m.impl("correlation", correlation_autograd);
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
