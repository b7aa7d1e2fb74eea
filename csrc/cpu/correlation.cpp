// CPU kernels of distancenet_ops::correlation (placeholder: registered by the CPU backend work).
#include <torch/library.h>
