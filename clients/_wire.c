/* The thin client's two per-chunk messages in compiled code (actprobe.clients._wire): the
 * common chunk it sends and the score reply it gets back.
 *
 * Why: in a blocking round trip the client's own Python runs cold (caches and branch predictors
 * cleared by the wait), at 3-5x its hot cost: checking, encoding and packing a chunk took about
 * 47 µs of a 424 µs round trip, decoding the reply and reading its fields about 20 µs
 * (docs/performance.md). Here each is one call on a few hundred bytes.
 *
 * The Python path is the definition, the fallback and what runs without this extension:
 *   encode_chunk  = msgpack_numpy.packb(protocol.chunk_message(step, encode_array(
 *                       protocol.as_actions(arr)), stride, t_ns)), and encode_array's map,
 *                   for a chunk after step 0 (no episode header, not a replay);
 *   decode_score  = client.decode_reply(payload) then client.score_fields(msg), for a reply
 *                   with status "ok".
 * Each takes the common case only and returns None for anything else, having built nothing
 * the caller keeps: the Python path then takes it and says what is wrong with it.
 * tests/test_compiled_wire.py compares the two byte for byte and field for field, on random,
 * edge-case and mutated input.
 *
 * Built by pip on install (setup.py, an optional extension: without a C compiler the client
 * installs and runs in pure Python). Plain C with the buffer protocol: no numpy headers. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "_msgpack_write.h"

static PyObject *k_ndarray, *k_data, *k_dtype, *k_shape, *s_f4, *s_f8;

/* ---- encode_chunk ------------------------------------------------------------------------------
 *
 * encode_chunk(arr, step, stride, t_ns, dim, max_abs) -> (payload, array_map) | None
 *
 * arr: an ndarray (the caller checks the type) of native little-endian float32 or float64, 2-D,
 * any strides; dim: the episode's action dimension (-1: any). None when arr is anything else,
 * has another D, or a value that is NaN, infinite or beyond ±max_abs (protocol.within_bounds).
 * payload: the chunk message's bytes; array_map: encode_array(arr), which the client keeps for
 * a replay. The key order and int forms are msgpack-python's for protocol.chunk_message. */

static unsigned char *w_bin_head(unsigned char *o, Py_ssize_t n) {
    if (n < 256) *o++ = 0xc4, *o++ = (unsigned char)n;
    else if (n < 65536) *o++ = 0xc5, o = w_be(o, (uint64_t)n, 2);
    else *o++ = 0xc6, o = w_be(o, (uint64_t)n, 4);
    return o;
}

#define W_BIN_KEY(o, lit) (o = w_bin_head(o, (Py_ssize_t)(sizeof(lit) - 1)), memcpy(o, lit, sizeof(lit) - 1), \
                           o + sizeof(lit) - 1)

/* Copy the (h, w) array in C order to `out`, checking each value; 0 when one is out of bounds. */
static int copy_checked(unsigned char *out, const Py_buffer *v, int is_f4, double max_abs) {
    const Py_ssize_t h = v->shape[0], w = v->shape[1], size = is_f4 ? 4 : 8;
    const Py_ssize_t s0 = v->strides ? v->strides[0] : w * size, s1 = v->strides ? v->strides[1] : size;
    for (Py_ssize_t i = 0; i < h; i++) {
        const char *row = (const char *)v->buf + i * s0;
        for (Py_ssize_t j = 0; j < w; j++, out += size) {
            double x;
            if (is_f4) {
                float f;
                memcpy(&f, row + j * s1, 4);
                x = f;
            } else memcpy(&x, row + j * s1, 8);
            if (!(fabs(x) <= max_abs)) return 0; /* NaN fails too */
            memcpy(out, row + j * s1, size);
        }
    }
    return 1;
}

static PyObject *encode_chunk(PyObject *self, PyObject *args) {
    PyObject *arr;
    long long step, stride, t_ns, dim;
    double max_abs;
    if (!PyArg_ParseTuple(args, "OLLLLd", &arr, &step, &stride, &t_ns, &dim, &max_abs)) return NULL;
#if !PY_LITTLE_ENDIAN
    Py_RETURN_NONE; /* the wire is little-endian: the Python path converts */
#endif
    Py_buffer v;
    if (PyObject_GetBuffer(arr, &v, PyBUF_RECORDS_RO) < 0) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    PyObject *result = NULL, *payload = NULL, *data = NULL;
    const char *f = v.format ? v.format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    const int is_f4 = f[0] == 'f' && f[1] == 0, is_f8 = f[0] == 'd' && f[1] == 0;
    if (v.ndim != 2 || !(is_f4 || is_f8) || v.shape[0] < 1 || v.shape[1] < 1 || (dim >= 0 && v.shape[1] != dim)) {
        result = Py_None, Py_INCREF(Py_None);
        goto done;
    }
    const Py_ssize_t nbytes = v.shape[0] * v.shape[1] * (is_f4 ? 4 : 8);
    if (nbytes > 0xffffffffLL) { /* beyond msgpack's bin32: the Python path refuses it, as packb does */
        result = Py_None, Py_INCREF(Py_None);
        goto done;
    }
    if (!(data = PyBytes_FromStringAndSize(NULL, nbytes))) goto done;
    if (!copy_checked((unsigned char *)PyBytes_AS_STRING(data), &v, is_f4, max_abs)) {
        result = Py_None, Py_INCREF(Py_None);
        goto done;
    }
    if (!(payload = PyBytes_FromStringAndSize(NULL, 128 + nbytes))) goto done;
    unsigned char *o0 = (unsigned char *)PyBytes_AS_STRING(payload), *o = o0;
    *o++ = 0x85; /* a map of 5: protocol.chunk_message's order */
    o = W_KEY(o, "v"), *o++ = 0x01;
    o = W_KEY(o, "step"), o = w_int(o, step);
    o = W_KEY(o, "actions"), *o++ = 0x84; /* encode_array's map of 4, bytes keys */
    o = W_BIN_KEY(o, "__ndarray__"), *o++ = 0xc3;
    o = W_BIN_KEY(o, "data"), o = w_bin_head(o, nbytes), memcpy(o, PyBytes_AS_STRING(data), nbytes), o += nbytes;
    o = W_BIN_KEY(o, "dtype"), o = w_str(o, is_f4 ? "<f4" : "<f8", 3);
    o = W_BIN_KEY(o, "shape"), *o++ = 0x92, o = w_int(o, v.shape[0]), o = w_int(o, v.shape[1]);
    o = W_KEY(o, "stride"), o = w_int(o, stride);
    o = W_KEY(o, "t_ns"), o = w_int(o, t_ns);
    if (_PyBytes_Resize(&payload, o - o0) < 0) goto done; /* (frees payload and sets it NULL) */
    PyObject *map = Py_BuildValue("{O:O,O:O,O:O,O:[nn]}", k_ndarray, Py_True, k_data, data, k_dtype,
                                  is_f4 ? s_f4 : s_f8, k_shape, v.shape[0], v.shape[1]);
    if (map) {
        result = PyTuple_Pack(2, payload, map);
        Py_DECREF(map);
    }
done:
    Py_XDECREF(payload);
    Py_XDECREF(data);
    PyBuffer_Release(&v);
    return result;
}

/* ---- decode_score ------------------------------------------------------------------------------
 *
 * decode_score(payload) -> (step, t_ns, sidecar, p, p_max, tau, model, alert) | None
 *
 * The fields client.score_fields reads from a status "ok" reply, built as msgpack-python
 * (raw=False) builds them. Taken: one map with str keys (any order; a repeated key's last value
 * counts, as in a dict), scalar values (nil, bool, int, float, str) except `model`, which may
 * also be a map of str keys to scalars; `status` "ok", `step` an int, `p`, `p_max`, `tau`
 * floats, `alert` a bool or nil, and nothing after the map. None for anything else:
 * other statuses, bytes keys, a value of another type, a malformed or truncated payload. */

typedef struct {
    const unsigned char *p, *end;
} Reader;

static int rd_be(Reader *r, int n, uint64_t *out) {
    if (r->end - r->p < n) return -1;
    uint64_t v = 0;
    for (int i = 0; i < n; i++) v = (v << 8) | r->p[i];
    r->p += n;
    *out = v;
    return 0;
}

/* a str's length after its head byte `c`; -1 when `c` is no str head */
static int rd_str_len(Reader *r, unsigned char c, uint64_t *n) {
    if ((c & 0xe0) == 0xa0) return *n = c & 0x1f, 0;
    if (c == 0xd9) return rd_be(r, 1, n);
    if (c == 0xda) return rd_be(r, 2, n);
    if (c == 0xdb) return rd_be(r, 4, n);
    return -1;
}

/* one scalar object; NULL (no error set) when the next object is not a scalar taken here */
static PyObject *rd_scalar(Reader *r) {
    if (r->p >= r->end) return NULL;
    const unsigned char c = *r->p++;
    uint64_t u, n;
    if (c <= 0x7f) return PyLong_FromLong(c);
    if (c >= 0xe0) return PyLong_FromLong((int8_t)c);
    switch (c) {
    case 0xc0: Py_RETURN_NONE;
    case 0xc2: Py_RETURN_FALSE;
    case 0xc3: Py_RETURN_TRUE;
    case 0xca: {
        if (rd_be(r, 4, &u)) return NULL;
        uint32_t w = (uint32_t)u;
        float f;
        memcpy(&f, &w, 4);
        return PyFloat_FromDouble(f);
    }
    case 0xcb: {
        if (rd_be(r, 8, &u)) return NULL;
        double d;
        memcpy(&d, &u, 8);
        return PyFloat_FromDouble(d);
    }
    case 0xcc: return rd_be(r, 1, &u) ? NULL : PyLong_FromUnsignedLongLong(u);
    case 0xcd: return rd_be(r, 2, &u) ? NULL : PyLong_FromUnsignedLongLong(u);
    case 0xce: return rd_be(r, 4, &u) ? NULL : PyLong_FromUnsignedLongLong(u);
    case 0xcf: return rd_be(r, 8, &u) ? NULL : PyLong_FromUnsignedLongLong(u);
    case 0xd0: return rd_be(r, 1, &u) ? NULL : PyLong_FromLongLong((int8_t)u);
    case 0xd1: return rd_be(r, 2, &u) ? NULL : PyLong_FromLongLong((int16_t)u);
    case 0xd2: return rd_be(r, 4, &u) ? NULL : PyLong_FromLongLong((int32_t)u);
    case 0xd3: return rd_be(r, 8, &u) ? NULL : PyLong_FromLongLong((int64_t)u);
    }
    if (rd_str_len(r, c, &n) || (uint64_t)(r->end - r->p) < n) return NULL;
    PyObject *s = PyUnicode_DecodeUTF8((const char *)r->p, (Py_ssize_t)n, NULL); /* strict, as msgpack */
    r->p += n;
    return s;
}

static int rd_map_len(Reader *r, uint64_t *n) {
    if (r->p >= r->end) return -1;
    const unsigned char c = *r->p++;
    if ((c & 0xf0) == 0x80) return *n = c & 0x0f, 0;
    if (c == 0xde) return rd_be(r, 2, n);
    if (c == 0xdf) return rd_be(r, 4, n);
    return -1;
}

static int next_is_map(const Reader *r) {
    return r->p < r->end && ((*r->p & 0xf0) == 0x80 || *r->p == 0xde || *r->p == 0xdf);
}

/* a flat map: str keys, scalar values */
static PyObject *rd_flat_map(Reader *r) {
    uint64_t n;
    if (rd_map_len(r, &n)) return NULL;
    PyObject *d = PyDict_New();
    for (uint64_t i = 0; d && i < n; i++) {
        PyObject *k = rd_scalar(r), *v = k && PyUnicode_CheckExact(k) ? rd_scalar(r) : NULL;
        if (!v || PyDict_SetItem(d, k, v) < 0) Py_CLEAR(d);
        Py_XDECREF(k);
        Py_XDECREF(v);
    }
    return d;
}

enum { F_STEP, F_T_NS, F_SIDECAR, F_P, F_P_MAX, F_TAU, F_MODEL, F_ALERT, F_STATUS, F_OTHER, F_N };

/* which field a str key names (its bytes read, no object built); -1 when the key is not a str */
static int rd_field(Reader *r) {
    uint64_t n;
    if (r->p >= r->end) return -1;
    const unsigned char c = *r->p++;
    if (rd_str_len(r, c, &n) || (uint64_t)(r->end - r->p) < n) return -1;
    const unsigned char *s = r->p;
    r->p += n;
#define IS(lit) (n == sizeof(lit) - 1 && memcmp(s, lit, sizeof(lit) - 1) == 0)
    const int k = IS("step") ? F_STEP : IS("t_ns") ? F_T_NS : IS("sidecar") ? F_SIDECAR : IS("p") ? F_P
                : IS("p_max") ? F_P_MAX : IS("tau") ? F_TAU : IS("model") ? F_MODEL : IS("alert") ? F_ALERT
                : IS("status") ? F_STATUS : F_OTHER;
#undef IS
    if (k == F_OTHER) { /* an unknown key must still be UTF-8, or msgpack refuses the whole reply */
        PyObject *key = PyUnicode_DecodeUTF8((const char *)s, (Py_ssize_t)n, NULL);
        if (!key) return -1;
        Py_DECREF(key);
    }
    return k;
}

static PyObject *decode_score(PyObject *self, PyObject *arg) {
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0) return NULL;
    Reader r = {(const unsigned char *)b.buf, (const unsigned char *)b.buf + b.len};
    PyObject *f[F_N] = {NULL}, *result = NULL;
    uint64_t count;
    if (rd_map_len(&r, &count)) goto done;
    for (uint64_t i = 0; i < count; i++) {
        const int k = rd_field(&r);
        if (k < 0) goto done;
        PyObject *v = k == F_MODEL && next_is_map(&r) ? rd_flat_map(&r) : rd_scalar(&r);
        if (!v) goto done;
        Py_XSETREF(f[k], v);
    }
    if (r.p != r.end || !f[F_STATUS] || !PyUnicode_CheckExact(f[F_STATUS]) ||
        PyUnicode_CompareWithASCIIString(f[F_STATUS], "ok") != 0 || !f[F_STEP] || !PyLong_CheckExact(f[F_STEP]))
        goto done;
    for (int k = F_P; k <= F_TAU; k++)
        if (!f[k] || !PyFloat_CheckExact(f[k])) goto done;
    if (f[F_ALERT] && f[F_ALERT] != Py_None && !PyBool_Check(f[F_ALERT])) goto done;
    if (!f[F_MODEL] || PyObject_IsTrue(f[F_MODEL]) != 1) { /* `msg.get("model") or {}` (a scalar or a flat map) */
        Py_XSETREF(f[F_MODEL], PyDict_New());
        if (!f[F_MODEL]) goto done;
    }
    result = PyTuple_Pack(8, f[F_STEP], f[F_T_NS] ? f[F_T_NS] : Py_None, f[F_SIDECAR] ? f[F_SIDECAR] : Py_None,
                          f[F_P], f[F_P_MAX], f[F_TAU], f[F_MODEL], f[F_ALERT] == Py_True ? Py_True : Py_False);
done:
    for (int k = 0; k < F_N; k++) Py_XDECREF(f[k]);
    PyBuffer_Release(&b);
    if (!result) { /* not the common reply (or out of memory): the Python path decides */
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    return result;
}

static PyMethodDef methods[] = {
    {"encode_chunk", encode_chunk, METH_VARARGS, "A chunk message after step 0 and its array map, or None."},
    {"decode_score", decode_score, METH_O, "A status-ok score reply's fields, or None."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_wire", "The thin client's compiled chunk and reply codec.",
                                    -1, methods};

PyMODINIT_FUNC PyInit__wire(void) {
    k_ndarray = PyBytes_FromString("__ndarray__"), k_data = PyBytes_FromString("data");
    k_dtype = PyBytes_FromString("dtype"), k_shape = PyBytes_FromString("shape");
    s_f4 = PyUnicode_InternFromString("<f4"), s_f8 = PyUnicode_InternFromString("<f8");
    if (!k_ndarray || !k_data || !k_dtype || !k_shape || !s_f4 || !s_f8) return NULL;
    return PyModule_Create(&module);
}
