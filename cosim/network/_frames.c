/* The frame link's queue, compiled: the vector engine's frame queue with the
 * frame bits drawn as they are needed (docs/model.md sections 3.4 and 3.9).
 *
 * Units: data in bit, frames are indices k of one link's frame grid (frame k
 * starts at k T_f; times are made from the indices by the caller).
 *
 * bits(frames, keys, par, out): out[j] = bits served by frame frames[j], the
 *   operations of cosim.network.service.FrameService._bits_of in numpy's
 *   order (so the same floats where the C library's log1p and log2 are
 *   numpy's; cosim.network.frame_kernel checks that before it uses this).
 * queue(t, need, tout, drop, keys, par, tf, deadline, kc, left, last): the link's own
 *   rules (cosim.network.link.FrameLink) packet by packet, FIFO, for packets put at
 *   times t[i] (s, non-decreasing) with need[i] bits, frames of tf s, relative deadline
 *   `deadline` (s, inf: none): a packet queued at the start of frame kc (first frame
 *   ka <= kc) first takes the bits of that frame still unused (left); otherwise it is
 *   served from frame max(kc + 1, ka) on; it is delivered at the end of the first frame
 *   by which its bits are served (within BIT_TOL), if that frame ends before its drop
 *   frame kd starts, else dropped at the start of kd.  Only events at or before frame
 *   boundary `last` happen: the first packet not resolved by then, and every later one,
 *   stays queued.  tout[i] is the time of packet i's departure or drop, k tf for frame
 *   boundary k (NaN: still queued), drop[i] 1 for a drop; returns (packets resolved,
 *   kc, left, frames drawn).
 *
 * keys: the Philox keys (two uint64 words each) of the fading stream (if
 * par[GAIN] is 1) and then of the decoding-error stream (if par[ERR] is 1).
 * Frame k's uniform of a stream is (w >> 11) 2^-53 with w word k mod 4 of
 * the block at counter k / 4 + 1 (cosim.network.counter).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_philox.h"

#if defined(__FAST_MATH__) || (defined(__FINITE_MATH_ONLY__) && __FINITE_MATH_ONLY__)
#error "_frames.c computes numpy's floats operation by operation: build it without fast math"
#endif

#define BIT_TOL 1e-6 /* cosim.network.service.BIT_TOL */
#define LAST_MAX ((int64_t)1 << 62) /* frame indices above it are refused (no overflow) */

/* par: the service, as cosim.network.frame_kernel lays it out */
enum { P_GAIN, P_RATE, P_ERR, P_SNR, P_N, P_QINV, P_EPS, P_CONST, P_LOG2E_SQ, P_MEAN,
       P_SIZE };

#define BATCH_MAX 256 /* frames computed in one batch, at most */
#define JOIN 2.0       /* frames: a batch spans an idle gap this short (its frames cost less
                        * than a batch of their own) */

typedef struct {
    int gain;     /* 0: every frame serves `cbits` (awgn, "paper"); 1: rayleigh fading */
    int shannon;  /* rate: 1 log2(1 + snr g), 0 the finite-blocklength rate */
    int err;      /* 1: decoding errors from the error stream */
    double snr, n, qinv, eps, cbits, log2e_sq, mean;
    uint64_t key[2][2];
    uint64_t blk[2];  /* per stream: the counter of the block in w (0: none yet) */
    uint64_t w[2][4];
    long long drawn;
    /* computed frames [b0, b0 + bn) and their bits; the batch's scratch */
    int64_t b0;
    Py_ssize_t bn;
    double bits[BATCH_MAX], ug[BATCH_MAX], ue[BATCH_MAX], v[BATCH_MAX];
} Service;

static inline double uniform(Service *s, int i, uint64_t k)
{
    uint64_t c = (k >> 2) + 1;
    if (s->blk[i] != c) {
        philox_block(c, s->key[i][0], s->key[i][1], s->w[i]);
        s->blk[i] = c;
    }
    return (double)(s->w[i][k & 3] >> 11) * (1.0 / 9007199254740992.0);
}

/* Bits of frames [k0, k0 + m) into out, m <= BATCH_MAX: FrameService._bits_of operation by
 * operation, one pass per operation as numpy makes them (so the independent frames of a
 * pass overlap in the processor, and the arithmetic passes vectorise). */
static void batch_bits(Service *s, uint64_t k0, Py_ssize_t m, double *out)
{
    double *ug = s->ug, *ue = s->ue, *v = s->v;
    Py_ssize_t j;
    s->drawn += m;
    if (s->err)
        for (j = 0; j < m; j++)
            ue[j] = uniform(s, s->gain, k0 + j);
    if (!s->gain) {
        for (j = 0; j < m; j++)
            out[j] = s->cbits;
    } else {
        for (j = 0; j < m; j++)
            ug[j] = -uniform(s, 0, k0 + j);
        for (j = 0; j < m; j++)
            ug[j] = log1p(ug[j]);
        const double msnr = -s->snr, n = s->n, l2 = s->log2e_sq, q = s->qinv;
        for (j = 0; j < m; j++)
            ug[j] = ug[j] * msnr + 1.0;  /* t = snr g + 1, snr g = log1p(-u) (-snr) */
        if (!s->shannon) {
            for (j = 0; j < m; j++) {
                double t = ug[j], x = t * t;
                x = 1.0 / x;
                x = 1.0 - x;
                x = x * l2;
                x = x / n;
                v[j] = sqrt(x) * q;
            }
        }
        for (j = 0; j < m; j++)
            out[j] = log2(ug[j]);
        if (!s->shannon) {
            for (j = 0; j < m; j++) {
                double r = out[j] - v[j];
                out[j] = (r >= 0.0 || isnan(r)) ? r : 0.0;  /* numpy.maximum(r, 0.0) */
            }
        }
        for (j = 0; j < m; j++)
            out[j] = out[j] * n;
    }
    if (s->err)
        for (j = 0; j < m; j++)
            if (ue[j] < s->eps)
                out[j] = 0.0;
}

/* Make frames [k, k + m) the computed batch (1 <= m <= BATCH_MAX). */
static void refill(Service *s, int64_t k, Py_ssize_t m)
{
    batch_bits(s, (uint64_t)k, m, s->bits);
    s->b0 = k;
    s->bn = m;
}

/* The link's frame grid (cosim.network.frame_grid): the first frame start at or after t, and
 * the drop frame of deadline dl for a packet first queued at frame ka (frames past `beyond`
 * and infinite deadlines give `beyond`). Each is the one k meeting conditions on k * tf, as
 * there (k * tf is non-decreasing in k), so the starting guess, from t times inv = 1 / tf
 * here, changes nothing. */
static inline int64_t first_frame(double t, double tf, double inv)
{
    int64_t k = t > 0.0 ? (int64_t)ceil(t * inv) : 0;
    while (k > 0 && (double)(k - 1) * tf >= t)
        k--;
    while ((double)k * tf < t)
        k++;
    return k;
}

static inline int64_t drop_frame(double dl, int64_t ka, double tf, double inv, int64_t beyond)
{
    if (!(dl < ((double)beyond + 2.0) * tf))
        return beyond;
    int64_t k = (int64_t)(dl * inv);
    while ((double)(k + 1) * tf <= dl)
        k++;
    while (k >= 0 && (double)k * tf > dl)
        k--;
    if (k < ka)
        k = ka;
    return k < beyond ? k : beyond;
}

/* A C-contiguous buffer of `size`-byte items whose format is one of `fmts` (NUL-separated). */
static int get(PyObject *obj, Py_buffer *view, int writable, Py_ssize_t size, const char *fmts,
               const char *what)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@')
        f++;
    if (view->itemsize == size) {
        for (const char *p = fmts; *p; p += strlen(p) + 1)
            if (strcmp(f, p) == 0)
                return 0;
    }
    PyBuffer_Release(view);
    PyErr_Format(PyExc_TypeError, "%s: wrong buffer type", what);
    return -1;
}

/* The buffers of one call: name, writable, item size and formats of each argument. */
typedef struct {
    const char *what;
    int writable;
    Py_ssize_t size;
    const char *fmts;
} Arg;

/* Acquire b[i] for o[i], i < n, as spec[i] says; returns how many were acquired (n: all). */
static int get_args(PyObject **o, Py_buffer *b, const Arg *spec, int n)
{
    int i = 0;
    for (; i < n; i++)
        if (get(o[i], &b[i], spec[i].writable, spec[i].size, spec[i].fmts, spec[i].what) < 0)
            break;
    return i;
}

#define F_I64 "q\0l\0"
#define F_U64 "Q\0L\0"
#define F_F64 "d\0"
#define F_U8 "B\0?\0b\0"

static int service(Service *s, Py_buffer *keys, Py_buffer *par)
{
    const double *p = (const double *)par->buf;
    if (par->len != P_SIZE * 8) {
        PyErr_SetString(PyExc_ValueError, "par must hold the service's 10 numbers");
        return -1;
    }
    memset(s, 0, sizeof *s);
    s->gain = p[P_GAIN] != 0.0;
    s->shannon = p[P_RATE] != 0.0;
    s->err = p[P_ERR] != 0.0;
    s->snr = p[P_SNR];
    s->n = p[P_N];
    s->qinv = p[P_QINV];
    s->eps = p[P_EPS];
    s->cbits = p[P_CONST];
    s->log2e_sq = p[P_LOG2E_SQ];
    s->mean = p[P_MEAN];
    s->b0 = -1;
    Py_ssize_t nk = s->gain + s->err;
    if (keys->len != nk * 16) {
        PyErr_SetString(PyExc_ValueError, "keys must hold one key (two words) per stream");
        return -1;
    }
    const uint64_t *k = (const uint64_t *)keys->buf;
    for (Py_ssize_t i = 0; i < nk; i++) {
        s->key[i][0] = k[2 * i];
        s->key[i][1] = k[2 * i + 1];
    }
    return 0;
}

static PyObject *bits(PyObject *self, PyObject *args)
{
    static const Arg spec[4] = {{"frames", 0, 8, F_I64}, {"keys", 0, 8, F_U64},
                                {"par", 0, 8, F_F64}, {"out", 1, 8, F_F64}};
    PyObject *o[4];
    Py_buffer b[4];
    int got = 0;
    PyObject *result = NULL;
    Service s;
    if (!PyArg_ParseTuple(args, "OOOO:bits", &o[0], &o[1], &o[2], &o[3]))
        return NULL;
    if ((got = get_args(o, b, spec, 4)) < 4)
        goto done;
    if (service(&s, &b[1], &b[2]) < 0)
        goto done;
    Py_ssize_t n = b[0].len / 8;
    if (b[3].len != b[0].len) {
        PyErr_SetString(PyExc_ValueError, "out must hold one float per frame");
        goto done;
    }
    const int64_t *fr = (const int64_t *)b[0].buf;
    double *out = (double *)b[3].buf;
    for (Py_ssize_t j = 0; j < n; j++) {
        if (fr[j] < 0 || fr[j] > LAST_MAX) {
            PyErr_SetString(PyExc_ValueError, "frame indices must be >= 0 and <= 2**62");
            goto done;
        }
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j = 0; j < n;) {  /* runs of consecutive frames, one batch each */
        Py_ssize_t e = j + 1;
        while (e < n && e - j < BATCH_MAX && fr[e] == fr[e - 1] + 1)
            e++;
        batch_bits(&s, (uint64_t)fr[j], e - j, out + j);
        j = e;
    }
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    for (int i = 0; i < got; i++)
        PyBuffer_Release(&b[i]);
    return result;
}

static PyObject *queue(PyObject *self, PyObject *args)
{
    static const Arg spec[6] = {{"t", 0, 8, F_F64}, {"need", 0, 8, F_F64},
                                {"tout", 1, 8, F_F64}, {"drop", 1, 1, F_U8},
                                {"keys", 0, 8, F_U64}, {"par", 0, 8, F_F64}};
    PyObject *o[6];
    Py_buffer b[6];
    long long kc, last;
    double tf, deadline, left;
    int got = 0;
    PyObject *result = NULL;
    Service s;
    if (!PyArg_ParseTuple(args, "OOOOOOddLdL:queue", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &tf, &deadline, &kc, &left, &last))
        return NULL;
    if ((got = get_args(o, b, spec, 6)) < 6)
        goto done;
    if (service(&s, &b[4], &b[5]) < 0)
        goto done;
    Py_ssize_t n = b[0].len / 8;
    if (b[1].len != 8 * n || b[2].len != 8 * n || b[3].len != n) {
        PyErr_SetString(PyExc_ValueError, "t, need, tout and drop must be equally long");
        goto done;
    }
    /* frame indices stay far from int64's end, and tf is no subnormal (1 / tf finite) */
    if (kc < -1 || kc > LAST_MAX || last < 0 || last > LAST_MAX || !(tf > 0.0)
        || !isfinite(1.0 / tf) || !(deadline >= 0.0)) {
        PyErr_SetString(PyExc_ValueError, "need -1 <= kc <= 2**62, 0 <= last <= 2**62, tf > 0 "
                        "(1 / tf finite) and deadline >= 0");
        goto done;
    }
    const double *t = (const double *)b[0].buf, *need = (const double *)b[1].buf;
    double *tout = (double *)b[2].buf;
    uint8_t *drop = (uint8_t *)b[3].buf;
    const double horizon = ((double)last + 1.0) * tf;
    for (Py_ssize_t j = 0; j < n; j++) {
        if (!(t[j] >= 0.0 && isfinite(t[j]))) {
            PyErr_SetString(PyExc_ValueError, "enqueueing times must be finite and >= 0 s");
            goto done;
        }
        if (!(need[j] > 0.0 && isfinite(need[j]))) {
            PyErr_SetString(PyExc_ValueError, "packet sizes must be finite and > 0 bit");
            goto done;
        }
    }
    int64_t *ka = PyMem_Malloc(n > 0 ? (size_t)n * sizeof(int64_t) : 1);
    if (ka == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    const int64_t beyond = last + 1;
    Py_ssize_t i, jq = 0;  /* packets [0, jq) have arrived by the frame searched */
    double queued = 0.0, served = 0.0;  /* the bits of packets [0, jq), of packets [0, i) */
    if (!(s.mean > 0.0))
        s.mean = s.n;  /* a batch size guess only */
    Py_BEGIN_ALLOW_THREADS
    const double inv = 1.0 / tf;
    for (Py_ssize_t j = 0; j < n; j++) {  /* first frames */
        if (j > 0 && t[j] == t[j - 1])  /* a batch of packets put at one instant */
            ka[j] = ka[j - 1];
        else
            ka[j] = t[j] > horizon ? beyond : first_frame(t[j], tf, inv);
    }
    double t_prev = -1.0;  /* the put time and first frame of the last drop frame computed */
    int64_t a_prev = -1, d_prev = 0;
    for (i = 0; i < n; served += need[i++]) {
        int64_t a = ka[i], ks, k, lim, d;
        double bi = need[i], rem, acc, hl;
        if (a > last)
            break;  /* it arrives after the end: it, and every later one, stay queued */
        if (t[i] != t_prev || a != a_prev) {
            d_prev = drop_frame(t[i] + deadline, a, tf, inv, beyond);
            t_prev = t[i];
            a_prev = a;
        }
        d = d_prev;
        if (a <= kc && left > 0.0) {  /* queued at the start of frame kc: its leftover first */
            if (bi <= left + BIT_TOL) {
                hl = left - bi;
                tout[i] = (double)(kc + 1) * tf;
                drop[i] = 0;
                left = hl > 0.0 ? hl : 0.0;
                continue;
            }
            ks = kc + 1;
            rem = bi - left;
        } else {
            ks = a <= kc ? kc + 1 : a;
            rem = bi;
        }
        lim = d < last ? d : last;  /* frames before the drop frame that end by `last` */
        acc = 0.0;
        for (k = ks; k < lim; k++) {
            Py_ssize_t j = (Py_ssize_t)(k - s.b0);
            if (j < 0 || j >= s.bn) {
                /* a new batch: about the frames until the link is predicted idle (at
                 * the mean bits per frame) for more than JOIN frames, from the packets of
                 * this call (a cost choice only: frame bits depend on the frame alone) */
                if (jq <= i) {  /* packets before i have all arrived */
                    queued = served;
                    jq = i;
                }
                while (jq < n && ka[jq] <= k)
                    queued += need[jq++];
                double end = (double)k + (queued - served - (bi - rem) - acc) / s.mean;
                while (jq < n && (double)ka[jq] < end + JOIN && end < (double)k + BATCH_MAX) {
                    double st = (double)ka[jq];
                    end = (st > end ? st : end) + need[jq] / s.mean;
                    queued += need[jq++];
                }
                double f = end - (double)k;  /* NaN or below 0 (rounding): one frame */
                Py_ssize_t m = !(f > 0.0) ? 1 : f < BATCH_MAX ? (Py_ssize_t)f + 1 : BATCH_MAX;
                if (m > last - k)
                    m = (Py_ssize_t)(last - k);
                refill(&s, k, m);
                j = 0;
            }
            acc += s.bits[j];
            if (acc >= rem - BIT_TOL)
                break;
        }
        if (k < lim) {
            hl = acc - rem;
            tout[i] = (double)(k + 1) * tf;
            drop[i] = 0;
            kc = k;
            left = hl > 0.0 ? hl : 0.0;
        } else if (d <= last) {
            tout[i] = (double)d * tf;
            drop[i] = 1;
            kc = d - 1;
            left = 0.0;
        } else {
            break;  /* not resolved by the end */
        }
    }
    for (Py_ssize_t j = i; j < n; j++)
        tout[j] = NAN;
    Py_END_ALLOW_THREADS
    PyMem_Free(ka);
    result = Py_BuildValue("nLdL", i, kc, left, s.drawn);
done:
    for (int j = 0; j < got; j++)
        PyBuffer_Release(&b[j]);
    return result;
}

static PyMethodDef methods[] = {
    {"bits", bits, METH_VARARGS,
     "bits(frames, keys, par, out): bits served by the given frames (int64 indices >= 0)."},
    {"queue", queue, METH_VARARGS,
     "queue(t, need, tout, drop, keys, par, tf, deadline, kc, left, last) -> (resolved, kc, "
     "left, frames drawn): the FIFO frame queue, packet by packet."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_cosim_frames",
    "The frame queue of the vector engine, compiled (see cosim.network.frame_kernel).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__cosim_frames(void)
{
    return PyModule_Create(&module);
}
