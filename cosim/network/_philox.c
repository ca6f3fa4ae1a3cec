/* Philox4x64-10 words at arbitrary stream indices: the compiled evaluator of
 * cosim.network.counter (docs/model.md section 3.4, "Frame draws").
 *
 * words(idx, keys, out): for each key i (two uint64 words) and each index
 * k = idx[j], out[i * n + j] is word k mod 4 of Philox4x64-10 with that key
 * at counter (k / 4 + 1, 0, 0, 0): output k of numpy.random.Philox(key=key)
 * read from its start.  Pure integer arithmetic, so bit for bit the words of
 * numpy's Philox and of counter.philox4x64 (the numpy evaluator); the tests
 * hold all three to each other.  The arguments are buffers of uint64 (numpy
 * arrays, C-contiguous); out must be writable and hold len(keys) / 2 * n words.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#include "_philox.h"

static int get(PyObject *obj, Py_buffer *view, int flags, const char *what)
{
    if (PyObject_GetBuffer(obj, view, flags | PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    if (view->itemsize != 8 || view->format == NULL
        || (strcmp(view->format, "Q") != 0 && strcmp(view->format, "<Q") != 0
            && strcmp(view->format, "=Q") != 0 && strcmp(view->format, "L") != 0
            && strcmp(view->format, "<L") != 0 && strcmp(view->format, "=L") != 0)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s must be a contiguous uint64 buffer", what);
        return -1;
    }
    return 0;
}

static PyObject *words(PyObject *self, PyObject *args)
{
    PyObject *o_idx, *o_keys, *o_out;
    Py_buffer b_idx, b_keys, b_out;
    if (!PyArg_ParseTuple(args, "OOO:words", &o_idx, &o_keys, &o_out))
        return NULL;
    if (get(o_idx, &b_idx, PyBUF_SIMPLE, "idx") < 0)
        return NULL;
    if (get(o_keys, &b_keys, PyBUF_SIMPLE, "keys") < 0) {
        PyBuffer_Release(&b_idx);
        return NULL;
    }
    if (get(o_out, &b_out, PyBUF_WRITABLE, "out") < 0) {
        PyBuffer_Release(&b_idx);
        PyBuffer_Release(&b_keys);
        return NULL;
    }
    Py_ssize_t n = b_idx.len / 8, nk = b_keys.len / 8, s = nk / 2;
    PyObject *result = NULL;
    if (nk % 2 != 0 || b_out.len / 8 != s * n) {
        PyErr_SetString(PyExc_ValueError, "keys must hold pairs and out len(keys) / 2 * n words");
        goto done;
    }
    const uint64_t *idx = (const uint64_t *)b_idx.buf, *keys = (const uint64_t *)b_keys.buf;
    uint64_t *out = (uint64_t *)b_out.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < s; i++) {
        uint64_t k0 = keys[2 * i], k1 = keys[2 * i + 1], w[4], have = 0;
        int valid = 0;
        uint64_t *row = out + i * n;
        for (Py_ssize_t j = 0; j < n; j++) {
            uint64_t k = idx[j], c = (k >> 2) + 1;
            if (!valid || c != have) {  /* neighbouring indices share their block */
                philox_block(c, k0, k1, w);
                have = c;
                valid = 1;
            }
            row[j] = w[k & 3];
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    PyBuffer_Release(&b_idx);
    PyBuffer_Release(&b_keys);
    PyBuffer_Release(&b_out);
    return result;
}

static PyMethodDef methods[] = {
    {"words", words, METH_VARARGS,
     "words(idx, keys, out): Philox4x64-10 words of each key at stream indices idx "
     "(uint64 buffers; out[i * n + j] for key i, index j)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_cosim_philox",
    "Philox4x64-10 words at arbitrary stream indices (compiled; see cosim.network.counter).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__cosim_philox(void)
{
    return PyModule_Create(&module);
}
