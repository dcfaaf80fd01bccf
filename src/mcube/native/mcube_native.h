/* Shared declarations of mcube's compiled kernels.
 *
 * Conventions, for every kernel in this folder:
 *  - arrays arrive as C-contiguous pointers with their sizes (the Python side
 *    declares dtype and contiguity with numpy.ctypeslib.ndpointer, so a wrong
 *    array is refused before it gets here);
 *  - indices and counts are int64_t, coordinates double;
 *  - nothing allocates memory the caller must free: outputs are written into
 *    arrays the caller made, sized by a counting call where needed;
 *  - no global state, so any number of threads may call any kernel at once
 *    (ctypes releases the GIL for the call; threading is done by the caller
 *    over disjoint ranges, see mcube.native.parallel).
 */
#ifndef MCUBE_NATIVE_H
#define MCUBE_NATIVE_H

#include <stdint.h>
#include <stddef.h>

#if defined(_WIN32)
#define MC_EXPORT __declspec(dllexport)
#else
#define MC_EXPORT __attribute__((visibility("default")))
#endif

typedef int64_t i64;
typedef int32_t i32;
typedef uint8_t u8;

#endif
