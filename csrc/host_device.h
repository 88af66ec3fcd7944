// DCVSM_HOST_DEVICE: a small function that the CPU kernels and, compiled by nvcc, the CUDA kernels share.
#pragma once

#if defined(__CUDACC__)
#define DCVSM_HOST_DEVICE __host__ __device__ __forceinline__
#else
#define DCVSM_HOST_DEVICE inline
#endif
