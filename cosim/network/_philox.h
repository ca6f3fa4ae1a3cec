/* Philox4x64-10, one block of four words at counter (c, 0, 0, 0): the one
 * definition shared by the compiled parts (_philox.c: words at chosen stream
 * indices; _frames.c: the frame queue).  Stream contract: docs/model.md
 * section 3.4, "Frame draws"; cosim.network.counter. */
#ifndef COSIM_PHILOX_H
#define COSIM_PHILOX_H
#include <stdint.h>

#define M0 0xD2E7470EE14C6C93ULL
#define M1 0xCA5A826395121157ULL
#define W0 0x9E3779B97F4A7C15ULL
#define W1 0xBB67AE8584CAA73BULL

static inline uint64_t mulhilo(uint64_t a, uint64_t b, uint64_t *hi)
{
#if defined(__SIZEOF_INT128__)
    __uint128_t p = (__uint128_t)a * b;
    *hi = (uint64_t)(p >> 64);
    return (uint64_t)p;
#else
    uint64_t al = a & 0xFFFFFFFFULL, ah = a >> 32, bl = b & 0xFFFFFFFFULL, bh = b >> 32;
    uint64_t ll = al * bl, lh = al * bh, hl = ah * bl, hh = ah * bh;
    uint64_t mid = (ll >> 32) + (lh & 0xFFFFFFFFULL) + (hl & 0xFFFFFFFFULL);
    *hi = hh + (lh >> 32) + (hl >> 32) + (mid >> 32);
    return a * b;
#endif
}

/* One block of four words at counter (c, 0, 0, 0). */
static inline void philox_block(uint64_t c, uint64_t k0, uint64_t k1, uint64_t w[4])
{
    uint64_t c0 = c, c1 = 0, c2 = 0, c3 = 0, hi0, hi1, lo0, lo1;
    for (int r = 0; r < 10; r++) {
        lo0 = mulhilo(M0, c0, &hi0);
        lo1 = mulhilo(M1, c2, &hi1);
        c0 = hi1 ^ c1 ^ k0;
        c1 = lo1;
        c2 = hi0 ^ c3 ^ k1;
        c3 = lo0;
        k0 += W0;
        k1 += W1;
    }
    w[0] = c0;
    w[1] = c1;
    w[2] = c2;
    w[3] = c3;
}

#endif
