/*
 * Links a generated controller against allocators that abort once armed: apc_init() may
 * allocate (DAQP sets up there), apc_step() must not. Reads a bench trajectory file.
 */
#include <stdio.h>
#include <stdlib.h>

#include "apc.h"

void *__real_malloc(size_t n);
void *__real_calloc(size_t n, size_t s);
void *__real_realloc(void *p, size_t n);
void __real_free(void *p);

static int armed;

static void guard(const char *what)
{
    if (armed) {
        fprintf(stderr, "alloc_guard: %s called inside apc_step\n", what);
        abort();
    }
}

void *__wrap_malloc(size_t n) { guard("malloc"); return __real_malloc(n); }
void *__wrap_calloc(size_t n, size_t s) { guard("calloc"); return __real_calloc(n, s); }
void *__wrap_realloc(void *p, size_t n) { guard("realloc"); return __real_realloc(p, n); }
void __wrap_free(void *p) { guard("free"); __real_free(p); }

int main(int argc, char **argv)
{
    FILE *f = argc > 1 ? fopen(argv[1], "r") : NULL;
    int steps, nx, ny, nd;
    if (!f || fscanf(f, "%d %d %d %d", &steps, &nx, &ny, &nd) != 4 || nx != APC_NX ||
        ny != APC_NY || nd != APC_ND)
        return 2;
    apc_float z0[APC_ND], xr[APC_NX + APC_NY], u[APC_NU];
    double v;
    for (int i = 0; i < APC_ND; ++i) {
        if (fscanf(f, "%lf", &v) != 1)
            return 2;
        z0[i] = (apc_float)v;
    }
    apc_workspace_t *ws = malloc(apc_workspace_size());
    apc_info_t info;
    if (!ws || apc_init(ws, z0) != APC_OK)
        return 2;
    int fallbacks = 0;
    for (int k = 0; k < steps; ++k) {
        for (int i = 0; i < APC_NX + APC_NY; ++i) {
            if (fscanf(f, "%lf", &v) != 1)
                return 2;
            xr[i] = (apc_float)v;
        }
        armed = 1;
        apc_step(ws, xr, xr + APC_NX, u, &info);
        armed = 0;
        fallbacks += info.fallback;
    }
    fclose(f);
    apc_release(ws);
    free(ws);
    printf("steps %d fallbacks %d\n", steps, fallbacks);
    return 0;
}
