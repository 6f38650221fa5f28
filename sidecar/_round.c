/* The sidecar's scoring of one round in compiled code: features, the ensemble's LSTM step and
 * the alert rule for every chunk of a round, in one call (actprobe.sidecar._round).
 *
 * Why: the network is tiny (3 members, 32-wide LSTM, a (B, 3) input), so at the batch sizes a
 * sidecar sees, the numpy path (Engine._score_round_python -> models/features.tce_batch,
 * acm_batch, time_feature, Normalizer, models/fast_step.FastStep, EpisodeTable.record_scores)
 * costs ~250 numpy calls per round: its time is call overhead, not arithmetic. This file
 * re-evaluates the same formulas, in the same precision (features in float64, the network in
 * float32), on the same arrays, equal up to rounding (summation order, fused multiply-adds, the
 * rational tanh below); the Python path stays the definition and the fallback, and
 * tests/test_compiled_round.py checks the two against each other on every reply and every table
 * column.
 *
 * score_round(...) first checks the whole round (shapes, dtypes, previous chunks where the Python
 * path would find them) and writes nothing when the round is not the common case; then it scores
 * every chunk. score_one(...) does the same for one chunk straight from its payload (the latency
 * path: decode_chunk's parse, the episode's next-step checks, then the same scoring). See
 * sidecar/compiled_round.py for the arguments. Their first argument is a cache of buffers from
 * new_cache() (below: one per CompiledRound).
 *
 * Built by pip on install (setup.py, an optional extension: when no compiler is there the
 * package installs without it and the sidecar serves through the Python path). Plain C with the
 * buffer protocol: no numpy headers at build time. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../clients/_msgpack_write.h"

#define MAX_HIDDEN 256
#define MAX_HEAD 256
#define MAX_MEMBERS 16
#define GIL_RELEASE_MIN_ROUND 64
#define N_OUT 8 /* a result row: compiled_round.RESULT_COLUMNS */

typedef struct {
    Py_buffer v;
    int held;
} Buf;

static PyObject *s_actions, *s_step, *s_stride, *s_slot;
static PyObject *s_h, *s_c, *s_p_max, *s_p_last, *s_alerted, *s_first_alert, *s_step_col, *s_dim, *s_chunks,
    *s_last_seen, *s_emb_idx, *s_timeout, *s_tau, *s_block, *s_row, *s_blocks;

/* The format character of a buffer, without a byte-order prefix ('<', '=', '@'). */
static char fmt_char(const Py_buffer *v) {
    const char *f = v->format ? v->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    if (f[0] && f[1]) return 0; /* a struct, not a scalar */
    return f[0];
}

/* A C-contiguous buffer of `attr` of `obj` (or of `obj` itself when attr is NULL) whose scalar
 * format is `fmt` (one of "fdilq?"; 'l' and 'q' both mean int64 when 8 bytes wide), with `ndim`
 * dimensions; writable when asked. Returns 0 and sets no exception on a mismatch. */
static int get_buf(PyObject *obj, PyObject *attr, Buf *b, const char *fmts, int ndim, int writable) {
    PyObject *o = attr ? PyObject_GetAttr(obj, attr) : (Py_INCREF(obj), obj);
    if (!o) return -1;
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, &b->v, flags) < 0) {
        Py_DECREF(o);
        PyErr_Clear();
        return 0;
    }
    Py_DECREF(o); /* the buffer holds its own reference to the exporter */
    b->held = 1;
    char f = fmt_char(&b->v);
    if (!f || !strchr(fmts, f) || b->v.ndim != ndim) return 0;
    if ((f == 'l' || f == 'q') && b->v.itemsize != 8) return 0;
    if (f == 'i' && b->v.itemsize != 4) return 0;
    return 1;
}

static void release(Buf *bufs, int n) {
    for (int i = 0; i < n; i++)
        if (bufs[i].held) {
            PyBuffer_Release(&bufs[i].v);
            bufs[i].held = 0;
        }
}

/* tanh in float32 as a rational function (the coefficients of Eigen's generic_fast_tanh_float):
 * at most 3.4e-7 from tanh (5 ulp), and with no library call the gate loops vectorize.
 * tests/test_compiled_round.py holds the step it is part of to the numpy one. */
static inline float tanh_f32(float x) {
    const float lim = 7.90531110763549805f;
    x = x > lim ? lim : (x < -lim ? -lim : x);
    const float x2 = x * x;
    float p = -2.76076847742355e-16f;
    p = p * x2 + 2.00018790482477e-13f;
    p = p * x2 + -8.60467152213735e-11f;
    p = p * x2 + 5.12229709037114e-08f;
    p = p * x2 + 1.48572235717979e-05f;
    p = p * x2 + 6.37261928875436e-04f;
    p = p * x2 + 4.89352455891786e-03f;
    p = p * x;
    float q = 1.19825839466702e-06f;
    q = q * x2 + 1.18534705686654e-04f;
    q = q * x2 + 2.26843463243900e-03f;
    q = q * x2 + 4.89352518554385e-03f;
    return p / q;
}

static inline float sigmoidf_(float z) { return 0.5f + 0.5f * tanh_f32(z * 0.5f); }

/* y[n] = the sum over k = 0, 1, ... of v[k] * W[k * N + n]: for each n the same additions in the
 * same order as the plain double loop (so the same float32 result), but 32 (then 8) outputs at a
 * time are kept in registers across k instead of being loaded and stored at every k. */
static inline __attribute__((always_inline)) void matvec_rows(float *restrict y, const float *restrict v,
                                                              const float *restrict W, Py_ssize_t K, Py_ssize_t N) {
    Py_ssize_t n0 = 0;
    for (; n0 + 32 <= N; n0 += 32) {
        float acc[32];
        for (int j = 0; j < 32; j++) acc[j] = 0.0f;
        for (Py_ssize_t k = 0; k < K; k++) {
            const float vk = v[k];
            const float *w = W + k * N + n0;
            for (int j = 0; j < 32; j++) acc[j] += vk * w[j];
        }
        for (int j = 0; j < 32; j++) y[n0 + j] = acc[j];
    }
    for (; n0 + 8 <= N; n0 += 8) { /* the heads' narrow layers (16, 8) */
        float acc[8];
        for (int j = 0; j < 8; j++) acc[j] = 0.0f;
        for (Py_ssize_t k = 0; k < K; k++) {
            const float vk = v[k];
            const float *w = W + k * N + n0;
            for (int j = 0; j < 8; j++) acc[j] += vk * w[j];
        }
        for (int j = 0; j < 8; j++) y[n0 + j] = acc[j];
    }
    for (; n0 < N; n0++) {
        float a = 0.0f;
        for (Py_ssize_t k = 0; k < K; k++) a += v[k] * W[k * N + n0];
        y[n0] = a;
    }
}

/* y[i] = tanh_f32(x[i] * scale) over a row, in a loop the compiler vectorizes (scale 0.5 gives
 * the sigmoid's inner tanh: sigmoidf_(z) = 0.5 + 0.5 tanh(z / 2)) */
static inline __attribute__((always_inline)) void tanh_row(float *restrict y, const float *restrict x, Py_ssize_t n,
                                                           float scale) {
    for (Py_ssize_t i = 0; i < n; i++) y[i] = tanh_f32(x[i] * scale);
}

/* an int attribute of obj in *out: 1; 0 when it is not an int in range; -1 with an exception */
static int long_attr(PyObject *obj, PyObject *name, long *out) {
    PyObject *o = PyObject_GetAttr(obj, name);
    if (!o) return -1;
    int ok = 0;
    if (PyLong_Check(o)) {
        int overflow;
        *out = PyLong_AsLongAndOverflow(o, &overflow);
        ok = *out == -1 && PyErr_Occurred() ? -1 : !overflow;
    }
    Py_DECREF(o);
    return ok;
}

enum { W_X, W_H, B_G, W1_H, W1_X, B1, W2, B2, W3, B3, N_W };
enum {
    T_H, T_C, T_PMAX, T_PLAST, T_ALERTED, T_FIRST, T_STEP, T_DIM, T_CHUNKS, T_SEEN, T_EMB, T_TIMEOUT, T_TAU, P_BLOCK,
    P_ROW, P_DATA, H0, C0, OUT, N_T
};

/* Everything pass 2 reads and writes, checked by pass 1. */
typedef struct {
    Py_ssize_t n, M, HID, G, H1, H2, cap, HC, D, n_tasks;
    const long *steps, *strides, *slots;
    const void **cur;
    const char *cur_f32;
    float *th, *tc, *blk;
    const float *h0, *c0, *wx, *wh, *bg, *w1h, *w1x, *b1, *w2, *b2, *w3, *b3;
    const int32_t *prow, *emb;
    const double *timeout, *tau_col;
    double *pmax_col, *plast, *seen, *out;
    char *alerted;
    int64_t *first_alert, *step_col, *chunks;
    int32_t *dim_col;
    double mean0, mean1, sd0, sd1, now;
    int use_lstm, acm_variant, time_variant;
} RoundArgs;

/* On x86-64 a copy for AVX2 + FMA and a baseline one, picked at load time by the CPU (fused
 * multiply-adds round once where numpy rounds twice: float32 differences of ~1e-7). */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define TARGET_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define TARGET_CLONES
#endif

TARGET_CLONES
static void score_chunks(const RoundArgs *R) {
    const Py_ssize_t n = R->n, M = R->M, HID = R->HID, G = R->G, H1 = R->H1, H2 = R->H2, cap = R->cap, HC = R->HC,
                     D = R->D, n_tasks = R->n_tasks;
    const long *steps = R->steps, *strides = R->strides, *slots = R->slots;
    float *th = R->th, *tc = R->tc, *blk = R->blk;
    const float *h0 = R->h0, *c0 = R->c0, *wx = R->wx, *wh = R->wh, *bg = R->bg, *w1h = R->w1h, *w1x = R->w1x,
                *b1 = R->b1, *w2 = R->w2, *b2 = R->b2, *w3 = R->w3, *b3 = R->b3;
    const int32_t *prow = R->prow, *emb = R->emb;
    const double *timeout = R->timeout, *tau_col = R->tau_col;
    double *pmax_col = R->pmax_col, *plast = R->plast, *seen = R->seen, *out = R->out;
    char *alerted = R->alerted;
    int64_t *first_alert = R->first_alert, *step_col = R->step_col, *chunks = R->chunks;
    int32_t *dim_col = R->dim_col;
    const double mean0 = R->mean0, mean1 = R->mean1, sd0 = R->sd0, sd1 = R->sd1, now = R->now;
    const int use_lstm = R->use_lstm, acm_variant = R->acm_variant, time_variant = R->time_variant;
    float gates[4 * MAX_HIDDEN], gh[4 * MAX_HIDDEN], act[4 * MAX_HIDDEN], h1[MAX_HIDDEN], c1[MAX_HIDDEN],
        tc1[MAX_HIDDEN], z1[MAX_HEAD], zx[MAX_HEAD], z2[MAX_HEAD];
    for (Py_ssize_t j = 0; j < n; j++) {
        const long st = steps[j], s = strides[j], sl = slots[j];
        const int first = st == 0;
        const int is_f32 = R->cur_f32[j];
        const void *cbuf = R->cur[j];
#define CUR(i, d) (is_f32 ? (double)((const float *)cbuf)[(i) * D + (d)] : ((const double *)cbuf)[(i) * D + (d)])
        float *prow_p = blk + (Py_ssize_t)prow[sl] * HC * D;
        /* TCE (models/features.tce_batch): the overlap prev[s:] vs cur[:H - s], else the last
         * executed action vs the first new one; 0 at step 0 */
        double tce = 0.0;
        if (!first) {
            long overlap = HC - s < HC ? HC - s : HC;
            if (overlap > 0) {
                double acc = 0.0;
                for (long i = 0; i < overlap; i++) {
                    long pi = s + i < 0 ? 0 : s + i;
                    if (pi > HC - 1) pi = HC - 1;
                    double row = 0.0;
                    for (Py_ssize_t d = 0; d < D; d++) {
                        double diff = (double)prow_p[pi * D + d] - CUR(i, d);
                        row += diff * diff;
                    }
                    acc += row / (double)D;
                }
                tce = acc / (double)overlap;
            } else {
                double row = 0.0;
                for (Py_ssize_t d = 0; d < D; d++) {
                    double diff = CUR(0, d) - (double)prow_p[(HC - 1) * D + d];
                    row += diff * diff;
                }
                tce = row / (double)D;
            }
        }
        /* ACM (acm_batch) */
        double acm, total = 0.0;
        if (acm_variant == 1) { /* l2_chunk */
            for (Py_ssize_t i = 0; i < HC * D; i++) total += CUR(0, i) * CUR(0, i); /* row-major: (i / D, i % D) */
            acm = sqrt(total);
        } else { /* rms_executed */
            long ex = s < 1 ? 1 : (s > HC ? HC : s);
            for (long i = 0; i < ex; i++) {
                double row = 0.0;
                for (Py_ssize_t d = 0; d < D; d++) row += CUR(i, d) * CUR(i, d);
                total += row;
            }
            acm = sqrt(total / (double)(ex * D));
        }
        /* time input (time_feature) */
        double tin = time_variant == 1 ? (double)st / (timeout[sl] - 1.0) : (double)st / 100.0;
        /* this chunk becomes the episode's previous chunk (kept as float32, prev_chunks.PREV_DTYPE) */
        for (Py_ssize_t i = 0; i < HC * D; i++) prow_p[i] = (float)CUR(0, i);
#undef CUR
        /* Normalizer, then float32 like FastStep */
        const float x[3] = {(float)((tce - mean0) / sd0), (float)((acm - mean1) / sd1), (float)tin};
        float psum = 0.0f;
        for (Py_ssize_t m = 0; m < M; m++) {
            float *hm = th + (m * cap + sl) * HID, *cm = tc + (m * cap + sl) * HID;
            const float *hin = first ? h0 + (m * n_tasks + emb[sl]) * HID : hm;
            const float *cin = first ? c0 + (m * n_tasks + emb[sl]) * HID : cm;
            if (use_lstm) {
                const float *wxm = wx + m * 3 * G, *whm = wh + m * HID * G, *bgm = bg + m * G;
                for (Py_ssize_t g = 0; g < G; g++) gates[g] = 0.0f;
                for (int k = 0; k < 3; k++)
                    for (Py_ssize_t g = 0; g < G; g++) gates[g] += x[k] * wxm[k * G + g];
                matvec_rows(gh, hin, whm, HID, G);
                for (Py_ssize_t g = 0; g < G; g++) gates[g] = (gates[g] + gh[g]) + bgm[g];
                /* torch's gate order: i, f, g, o; sigmoidf_ for i, f and o, tanh for g, row by row */
                tanh_row(act, gates, 2 * HID, 0.5f);
                tanh_row(act + 2 * HID, gates + 2 * HID, HID, 1.0f);
                tanh_row(act + 3 * HID, gates + 3 * HID, HID, 0.5f);
                for (Py_ssize_t k = 0; k < HID; k++) {
                    const float ig = 0.5f + 0.5f * act[k], fg = 0.5f + 0.5f * act[HID + k], gg = act[2 * HID + k];
                    c1[k] = fg * cin[k] + ig * gg;
                }
                tanh_row(tc1, c1, HID, 1.0f);
                for (Py_ssize_t k = 0; k < HID; k++) h1[k] = tc1[k] * (0.5f + 0.5f * act[3 * HID + k]);
            } else {
                memcpy(h1, hin, HID * sizeof(float));
                memcpy(c1, cin, HID * sizeof(float));
            }
            const float *w1hm = w1h + m * HID * H1, *w1xm = w1x + m * 3 * H1, *b1m = b1 + m * H1,
                        *w2m = w2 + m * H1 * H2, *b2m = b2 + m * H2, *w3m = w3 + m * H2;
            for (Py_ssize_t o = 0; o < H1; o++) zx[o] = 0.0f;
            matvec_rows(z1, h1, w1hm, HID, H1);
            for (int k = 0; k < 3; k++)
                for (Py_ssize_t o = 0; o < H1; o++) zx[o] += x[k] * w1xm[k * H1 + o];
            for (Py_ssize_t o = 0; o < H1; o++) {
                float v = (z1[o] + zx[o]) + b1m[o];
                z1[o] = v > 0.0f ? v : 0.0f;
            }
            matvec_rows(z2, z1, w2m, H1, H2);
            float logit = 0.0f;
            for (Py_ssize_t o = 0; o < H2; o++) {
                float v = z2[o] + b2m[o];
                logit += (v > 0.0f ? v : 0.0f) * w3m[o];
            }
            logit += b3[m];
            psum += sigmoidf_(logit);
            memcpy(hm, h1, HID * sizeof(float));
            memcpy(cm, c1, HID * sizeof(float));
        }
        const double p = M == 1 ? (double)psum : (double)(psum / (float)M);
        /* the alert rule (EpisodeTable.record_scores): running max >= tau, first crossing alerts */
        const double old_max = pmax_col[sl]; /* np.maximum: NaN wins */
        const double pm = first ? p : ((isnan(old_max) || old_max > p) ? old_max : p);
        const int was = alerted[sl] && !first, alert = pm >= tau_col[sl], fresh = alert && !was;
        pmax_col[sl] = pm;
        plast[sl] = p;
        alerted[sl] = (char)(alert || was);
        if (fresh) first_alert[sl] = st;
        step_col[sl] = st;
        dim_col[sl] = (int32_t)D;
        chunks[sl] += 1;
        seen[sl] = now;
        double *o = out + j * N_OUT;
        o[0] = p, o[1] = pm, o[2] = alert, o[3] = fresh, o[4] = tce, o[5] = acm, o[6] = tin, o[7] = tau_col[sl];
    }
}

/* score_round(msgs, infos, table, prev, block_id, block, weights, use_lstm, h0, c0,
 *             mean0, mean1, std0, std1, eps, acm_variant, time_variant, now, out)
 * (each episode's tau is the table's tau column)
 * -> n (every chunk scored, results in out[:n]), a list of slots that need a row in the block
 *    first (nothing written), or None (not the common case: nothing written). */
/* The buffers of the weights and of the table's columns, kept between calls (a capsule per
 * CompiledRound, made by new_cache()): a buffer export costs ~0.35 us on these machines and a
 * round of one chunk asked for 29 of them, most of its call's time. An entry is the object it
 * was taken from (a strong reference) and its buffer; a call takes the attribute again and reuses
 * the entry while it is the same object (an array never changes its memory or shape while
 * exported; the table replaces its arrays when it grows, and the entry follows). One cache is
 * used by one thread at a time (the engine's serving thread). */
enum { N_CACHED = N_W + N_T };
typedef struct {
    PyObject *key;
    Buf b;
    int ok;
} Cached;

static void cache_clear(Cached *c) {
    for (int i = 0; i < N_CACHED; i++) {
        release(&c[i].b, 1);
        Py_CLEAR(c[i].key);
        c[i].ok = 0;
    }
}

static void cache_destroy(PyObject *capsule) {
    Cached *c = PyCapsule_GetPointer(capsule, "actprobe._round.cache");
    if (c) {
        cache_clear(c);
        PyMem_Free(c);
    }
}

static PyObject *new_cache(PyObject *self, PyObject *args) {
    Cached *c = PyMem_Calloc(N_CACHED, sizeof(Cached));
    if (!c) return PyErr_NoMemory();
    PyObject *cap = PyCapsule_New(c, "actprobe._round.cache", cache_destroy);
    if (!cap) PyMem_Free(c);
    return cap;
}

/* get_buf through cache entry `e`: *out points at the entry's buffer (valid until the entry is
 * taken for another object). 1, 0 (not usable) or -1 with an exception, as get_buf. */
static int get_cached(Cached *e, PyObject *obj, PyObject *attr, Buf **out, const char *fmts, int ndim, int writable) {
    PyObject *o = attr ? PyObject_GetAttr(obj, attr) : (Py_INCREF(obj), obj);
    if (!o) return -1;
    *out = &e->b;
    if (e->key == o) {
        Py_DECREF(o);
        return e->ok;
    }
    release(&e->b, 1);
    Py_XSETREF(e->key, o);
    e->ok = get_buf(o, NULL, &e->b, fmts, ndim, writable);
    return e->ok;
}

/* The weights' and the table's buffers (through the cache), with their shapes checked against
 * one another. */
typedef struct {
    Buf *w[N_W], *t[N_T];
} Bufs;

/* 1 (usable: B filled), 0 (not the common case) or -1 (an exception). `n`: the round's chunks
 * (the results' buffer must hold them). */
static int round_buffers(Cached *cached, PyObject *weights, PyObject *table, PyObject *prev, PyObject *block,
                         PyObject *h0o, PyObject *c0o, PyObject *outo, Py_ssize_t n, Bufs *B) {
    Buf **w = B->w, **t = B->t;
    int ok = 1;
    if (PyTuple_GET_SIZE(weights) != N_W) return 0;
    for (int i = 0; i < N_W && ok; i++) {
        int nd = (i == W_X || i == W_H || i == W1_H || i == W1_X || i == W2 || i == W3 || i == B_G || i == B1 ||
                  i == B2 || i == B3) ? 3 : 0;
        int r = get_cached(&cached[i], PyTuple_GET_ITEM(weights, i), NULL, &w[i], "f", nd, 0);
        if (r < 0) return -1;
        ok = r;
    }
    struct { PyObject *obj, *attr; const char *fmt; int ndim; } spec[N_T] = {
        {table, s_h, "f", 3}, {table, s_c, "f", 3}, {table, s_p_max, "d", 1}, {table, s_p_last, "d", 1},
        {table, s_alerted, "?", 1}, {table, s_first_alert, "lq", 1}, {table, s_step_col, "lq", 1},
        {table, s_dim, "i", 1}, {table, s_chunks, "lq", 1}, {table, s_last_seen, "d", 1}, {table, s_emb_idx, "i", 1},
        {table, s_timeout, "d", 1}, {table, s_tau, "d", 1}, {prev, s_block, "i", 1}, {prev, s_row, "i", 1}, {block, NULL, "f", 3},
        {h0o, NULL, "f", 3}, {c0o, NULL, "f", 3}, {outo, NULL, "d", 2}};
    for (int i = 0; i < N_T && ok; i++) {
        int wr = !(i == T_EMB || i == T_TIMEOUT || i == T_TAU || i == P_BLOCK || i == P_ROW || i == H0 || i == C0);
        int r = get_cached(&cached[N_W + i], spec[i].obj, spec[i].attr, &t[i], spec[i].fmt, spec[i].ndim, wr);
        if (r < 0) return -1;
        ok = r;
    }
    if (!ok) return 0;

    /* shapes: weights (M, in, out); table (M, cap, H); block (rows, Hc, D); out (>= n, N_OUT) */
    const Py_ssize_t M = w[W_H]->v.shape[0], HID = w[W_H]->v.shape[1], G = w[W_H]->v.shape[2];
    const Py_ssize_t H1 = w[W1_H]->v.shape[2];
    const Py_ssize_t cap = t[T_H]->v.shape[1];
    for (int i = 0; i < N_W; i++)
        if (w[i]->v.shape[0] != M) return 0;
    if (w[B_G]->v.shape[1] != 1 || w[B_G]->v.shape[2] != G || w[B1]->v.shape[1] != 1 || w[B1]->v.shape[2] != H1 ||
        w[B2]->v.shape[1] != 1 || w[B2]->v.shape[2] != w[W2]->v.shape[2] || w[B3]->v.shape[1] != 1 ||
        w[B3]->v.shape[2] != 1 || t[T_C]->v.shape[2] != HID || t[C0]->v.shape[0] != M || t[C0]->v.shape[2] != HID)
        return 0;
    if (G != 4 * HID || HID > MAX_HIDDEN || H1 > MAX_HEAD || w[W2]->v.shape[2] > MAX_HEAD || M > MAX_MEMBERS ||
        w[W_X]->v.shape[1] != 3 || w[W_X]->v.shape[2] != G || w[W1_H]->v.shape[1] != HID || w[W1_X]->v.shape[1] != 3 ||
        w[W1_X]->v.shape[2] != H1 || w[W2]->v.shape[1] != H1 || w[W3]->v.shape[1] != w[W2]->v.shape[2] ||
        w[W3]->v.shape[2] != 1 || t[T_H]->v.shape[0] != M || t[T_H]->v.shape[2] != HID || t[T_C]->v.shape[0] != M ||
        t[T_C]->v.shape[1] != cap || t[H0]->v.shape[0] != M || t[H0]->v.shape[2] != HID ||
        t[C0]->v.shape[1] != t[H0]->v.shape[1] || t[OUT]->v.shape[0] < n || t[OUT]->v.shape[1] != N_OUT)
        return 0;
    for (int i = T_PMAX; i <= T_TAU; i++)
        if (t[i]->v.shape[0] < cap) return 0;
    if (t[P_BLOCK]->v.shape[0] < cap || t[P_ROW]->v.shape[0] < cap) return 0;
    return 1;
}

/* RoundArgs from checked buffers: everything but the chunks (n, steps, strides, slots, cur,
 * cur_f32), which the caller sets. */
static void round_args(RoundArgs *R, const Bufs *B, int use_lstm, double mean0, double mean1, double std0,
                       double std1, double eps, int acm_variant, int time_variant, double now) {
    Buf *const *w = B->w, *const *t = B->t;
    *R = (RoundArgs){
        .M = w[W_H]->v.shape[0], .HID = w[W_H]->v.shape[1], .G = w[W_H]->v.shape[2], .H1 = w[W1_H]->v.shape[2],
        .H2 = w[W2]->v.shape[2], .cap = t[T_H]->v.shape[1], .HC = t[P_DATA]->v.shape[1], .D = t[P_DATA]->v.shape[2],
        .n_tasks = t[H0]->v.shape[1],
        .th = t[T_H]->v.buf, .tc = t[T_C]->v.buf, .blk = t[P_DATA]->v.buf, .h0 = t[H0]->v.buf, .c0 = t[C0]->v.buf,
        .wx = w[W_X]->v.buf, .wh = w[W_H]->v.buf, .bg = w[B_G]->v.buf, .w1h = w[W1_H]->v.buf, .w1x = w[W1_X]->v.buf,
        .b1 = w[B1]->v.buf, .w2 = w[W2]->v.buf, .b2 = w[B2]->v.buf, .w3 = w[W3]->v.buf, .b3 = w[B3]->v.buf,
        .prow = t[P_ROW]->v.buf, .emb = t[T_EMB]->v.buf, .timeout = t[T_TIMEOUT]->v.buf,
        .pmax_col = t[T_PMAX]->v.buf, .plast = t[T_PLAST]->v.buf, .seen = t[T_SEEN]->v.buf, .out = t[OUT]->v.buf,
        .alerted = t[T_ALERTED]->v.buf, .first_alert = t[T_FIRST]->v.buf, .step_col = t[T_STEP]->v.buf,
        .chunks = t[T_CHUNKS]->v.buf, .dim_col = t[T_DIM]->v.buf, .mean0 = mean0, .mean1 = mean1,
        .sd0 = std0 + eps, .sd1 = std1 + eps, .tau_col = t[T_TAU]->v.buf, .now = now, .use_lstm = use_lstm,
        .acm_variant = acm_variant, .time_variant = time_variant};
}

static PyObject *score_round(PyObject *self, PyObject *args) {
#if PY_BIG_ENDIAN
    Py_RETURN_NONE; /* the formats are read as little-endian: the Python path serves */
#endif
    PyObject *cache, *msgs, *infos, *table, *prev, *block, *weights, *h0o, *c0o, *outo;
    long block_id;
    int use_lstm, acm_variant, time_variant;
    double mean0, mean1, std0, std1, eps, now;
    if (!PyArg_ParseTuple(args, "OO!O!OOlOO!pOOdddddiidO", &cache, &PyList_Type, &msgs, &PyList_Type, &infos, &table, &prev,
                          &block_id, &block, &PyTuple_Type, &weights, &use_lstm, &h0o, &c0o, &mean0, &mean1, &std0,
                          &std1, &eps, &acm_variant, &time_variant, &now, &outo))
        return NULL;
    Cached *cached = PyCapsule_GetPointer(cache, "actprobe._round.cache");
    if (!cached) return NULL;
    Py_ssize_t n = PyList_GET_SIZE(msgs);
    if (PyList_GET_SIZE(infos) != n || n == 0) Py_RETURN_NONE;

    Bufs B;
    Buf **t = B.t;
    Buf *acts = NULL;
    long *steps = NULL, *strides = NULL, *slots = NULL;
    const void **cur = NULL;
    char *cur_f32 = NULL;
    PyObject *result = NULL, *moves = NULL;
    int ok = round_buffers(cached, weights, table, prev, block, h0o, c0o, outo, n, &B);
    if (ok < 0) goto fail;
    if (!ok) goto not_common;
    const Py_ssize_t cap = t[T_H]->v.shape[1];
    const Py_ssize_t rows = t[P_DATA]->v.shape[0], HC = t[P_DATA]->v.shape[1], D = t[P_DATA]->v.shape[2];
    const Py_ssize_t n_tasks = t[H0]->v.shape[1];

    /* pass 1: check everything, write nothing */
    acts = PyMem_Calloc(n, sizeof(Buf));
    steps = PyMem_Malloc(3 * n * sizeof(long));
    cur = PyMem_Malloc(n * sizeof(void *));
    cur_f32 = PyMem_Malloc(n);
    if (!acts || !steps || !cur || !cur_f32) {
        PyErr_NoMemory();
        goto fail;
    }
    strides = steps + n;
    slots = steps + 2 * n;
    const int32_t *pblock = t[P_BLOCK]->v.buf, *prow = t[P_ROW]->v.buf, *emb = t[T_EMB]->v.buf;
    const double *timeout = t[T_TIMEOUT]->v.buf;
    for (Py_ssize_t j = 0; j < n; j++) {
        /* held while attribute look-ups (which may run Python code) happen */
        PyObject *m = PyList_GET_ITEM(msgs, j), *info = PyList_GET_ITEM(infos, j);
        Py_INCREF(m);
        Py_INCREF(info);
        long st = 0, sd = 0, sl = 0;
        int a1 = long_attr(m, s_step, &st), a2 = a1 < 0 ? -1 : long_attr(m, s_stride, &sd);
        int a3 = a2 < 0 ? -1 : long_attr(info, s_slot, &sl);
        int r = a3 < 0 ? -1 : get_buf(m, s_actions, &acts[j], "fd", 2, 0);
        Py_DECREF(m);
        Py_DECREF(info);
        if (a1 < 0 || a2 < 0 || a3 < 0 || r < 0) goto fail;
        if (PyList_GET_SIZE(msgs) != n || PyList_GET_SIZE(infos) != n) goto not_common; /* changed meanwhile */
        if (!a1 || !a2 || !a3 || st < 0 || sd < 1 || sl < 0 || sl >= cap) goto not_common;
        steps[j] = st, strides[j] = sd, slots[j] = sl;
        if (!r || acts[j].v.shape[0] != HC || acts[j].v.shape[1] != D) goto not_common;
        cur[j] = acts[j].v.buf;
        cur_f32[j] = fmt_char(&acts[j].v) == 'f';
        if (time_variant == 1 && !(timeout[sl] >= 2.0)) goto not_common; /* the Python path says why */
        if (st == 0) {
            if (emb[sl] < 0 || emb[sl] >= n_tasks) goto not_common;
            if (pblock[sl] != block_id) { /* a new row in this shape's block: the caller moves it */
                if (!moves && !(moves = PyList_New(0))) goto fail;
                PyObject *v = PyLong_FromLong(sl);
                if (!v || PyList_Append(moves, v) < 0) {
                    Py_XDECREF(v);
                    goto fail;
                }
                Py_DECREF(v);
            }
        } else if (pblock[sl] != block_id) {
            goto not_common; /* its previous chunk has another shape */
        }
        if (pblock[sl] == block_id && (prow[sl] < 0 || prow[sl] >= rows)) goto not_common;
    }
    if (moves) {
        result = moves;
        moves = NULL;
        goto done;
    }

    /* pass 2: score */
    RoundArgs R;
    round_args(&R, &B, use_lstm, mean0, mean1, std0, std1, eps, acm_variant, time_variant, now);
    R.n = n, R.steps = steps, R.strides = strides, R.slots = slots, R.cur = cur, R.cur_f32 = cur_f32;
    /* Other threads may run while a large round is scored (the embedding worker, Zenoh's
     * callbacks); a small one keeps the GIL: handing it over and back can cost a switch interval. */
    PyThreadState *saved = n >= GIL_RELEASE_MIN_ROUND ? PyEval_SaveThread() : NULL;
    score_chunks(&R);
    if (saved) PyEval_RestoreThread(saved);
    result = PyLong_FromSsize_t(n);
    goto done;

not_common:
    result = Py_None;
    Py_INCREF(result);
    goto done;
fail:
    result = NULL;
done:
    Py_XDECREF(moves);
    if (acts) {
        release(acts, (int)n);
        PyMem_Free(acts);
    }
    PyMem_Free(steps);
    PyMem_Free((void *)cur);
    PyMem_Free(cur_f32);
    return result;
}

/* ---- decode_chunk: the common chunk message, decoded in one pass ------------------------------
 *
 * decode_chunk(payload, max_bytes, max_abs) -> (step, stride, t_ns, replay, want_score, alerted,
 * dtype, h, d, data) or None. It takes exactly what protocol.fast_chunk takes, or less: a map of at
 * most 8 distinct str keys among v, step, actions, stride, t_ns, replay, want_score, alerted; v == 1;
 * step and stride ints >= 1; t_ns an int or nil; replay, want_score and alerted bools or nil (a
 * replay to a new owner can carry all eight: taking it here keeps a failover's rebuild of long
 * episodes off the general path); actions a 4-entry
 * array map (openpi's layout: all keys str or all bin) of dtype "<f4" or "<f8", shape [h, d]
 * (ints >= 1) and data bytes of h * d * itemsize, every value within +-max_abs. Anything else
 * (duplicate keys, ext types, "<f2", trailing bytes, ...) is None: the caller then asks
 * protocol.fast_chunk, whose answer is the definition (tests/test_compiled_round.py compares
 * the two on valid, altered and random payloads). */

typedef struct {
    const unsigned char *p, *end;
} Reader;

static int rd_u(Reader *r, int n, uint64_t *out) {
    if (r->end - r->p < n) return 0;
    uint64_t v = 0;
    for (int i = 0; i < n; i++) v = (v << 8) | r->p[i];
    r->p += n;
    *out = v;
    return 1;
}

/* a str (is_bin = 0) or bin (is_bin = 1) header: its bytes in *s, *len */
static int rd_raw(Reader *r, int *is_bin, const unsigned char **s, uint64_t *len) {
    if (r->p >= r->end) return 0;
    unsigned char c = *r->p++;
    uint64_t n;
    if ((c & 0xe0) == 0xa0) n = c & 0x1f, *is_bin = 0;
    else if (c == 0xd9) { if (!rd_u(r, 1, &n)) return 0; *is_bin = 0; }
    else if (c == 0xda) { if (!rd_u(r, 2, &n)) return 0; *is_bin = 0; }
    else if (c == 0xdb) { if (!rd_u(r, 4, &n)) return 0; *is_bin = 0; }
    else if (c == 0xc4) { if (!rd_u(r, 1, &n)) return 0; *is_bin = 1; }
    else if (c == 0xc5) { if (!rd_u(r, 2, &n)) return 0; *is_bin = 1; }
    else if (c == 0xc6) { if (!rd_u(r, 4, &n)) return 0; *is_bin = 1; }
    else return 0;
    if ((uint64_t)(r->end - r->p) < n) return 0;
    *s = r->p, *len = n;
    r->p += n;
    return 1;
}

enum { INT_NONE, INT_SIGNED, INT_UNSIGNED_BIG };
/* an int (not a bool): INT_SIGNED with *v, or INT_UNSIGNED_BIG (> INT64_MAX) with *u; nil gives
 * *is_nil = 1; anything else 0 */
static int rd_int(Reader *r, int64_t *v, uint64_t *u, int *kind, int *is_nil) {
    if (r->p >= r->end) return 0;
    unsigned char c = *r->p++;
    uint64_t x;
    *is_nil = 0;
    if (c <= 0x7f) { *v = c; *kind = INT_SIGNED; return 1; }
    if (c >= 0xe0) { *v = (int8_t)c; *kind = INT_SIGNED; return 1; }
    if (c == 0xc0) { *is_nil = 1; *kind = INT_NONE; return 1; }
    if (c >= 0xcc && c <= 0xcf) {
        if (!rd_u(r, 1 << (c - 0xcc), &x)) return 0;
        if (x > (uint64_t)INT64_MAX) { *u = x; *kind = INT_UNSIGNED_BIG; return 1; }
        *v = (int64_t)x; *kind = INT_SIGNED; return 1;
    }
    if (c >= 0xd0 && c <= 0xd3) {
        int n = 1 << (c - 0xd0);
        if (!rd_u(r, n, &x)) return 0;
        if (n == 1) *v = (int8_t)x;
        else if (n == 2) *v = (int16_t)x;
        else if (n == 4) *v = (int32_t)x;
        else *v = (int64_t)x;
        *kind = INT_SIGNED;
        return 1;
    }
    return 0;
}

/* a map (fix 0x80, 16-bit 0xde, 32-bit 0xdf) or an array (0x90, 0xdc, 0xdd) header: its length */
static int rd_container(Reader *r, uint64_t *n, unsigned char fix, unsigned char c16) {
    if (r->p >= r->end) return 0;
    unsigned char c = *r->p++;
    if ((c & 0xf0) == fix) { *n = c & 0x0f; return 1; }
    if (c == c16) return rd_u(r, 2, n);
    if (c == c16 + 1) return rd_u(r, 4, n);
    return 0;
}

static int rd_map(Reader *r, uint64_t *n) { return rd_container(r, n, 0x80, 0xde); }
static int rd_array(Reader *r, uint64_t *n) { return rd_container(r, n, 0x90, 0xdc); }

/* a bool or nil: 1 true, 0 false or nil; -1 anything else */
static int rd_flag(Reader *r) {
    if (r->p >= r->end) return -1;
    unsigned char c = *r->p++;
    return c == 0xc3 ? 1 : (c == 0xc2 || c == 0xc0) ? 0 : -1;
}

static int key_is(const unsigned char *s, uint64_t n, const char *name) {
    return strlen(name) == n && memcmp(s, name, n) == 0;
}

/* A chunk message as decode_chunk takes it. */
typedef struct {
    int64_t step, stride, t_ns, shape[2];
    uint64_t t_big, dtype_len, data_len;
    int t_kind, replay, want, alerted, itemsize;
    const unsigned char *dtype, *data;
} Chunk;

/* Parse the common chunk message of `len` bytes at `buf` into *c: 1, or 0 when it is not the
 * common case (see decode_chunk). */
static int parse_chunk(const unsigned char *buf, Py_ssize_t len_all, long long max_bytes, double max_abs, Chunk *c) {
    Reader r = {buf, buf + len_all};
    int64_t v = 0;
    uint64_t n, big;
    int have = 0, kind, nil, is_bin;
    const unsigned char *s;
    uint64_t len;
    memset(c, 0, sizeof(*c));
    c->t_kind = INT_NONE;
    enum { F_V = 1, F_STEP = 2, F_ACTIONS = 4, F_STRIDE = 8, F_TNS = 16, F_REPLAY = 32, F_WANT = 64, F_ALERTED = 128 };
    if ((max_bytes != -1 && len_all > max_bytes) || !rd_map(&r, &n) || n > 8) return 0; /* -1: no limit */
    for (uint64_t i = 0; i < n; i++) {
        if (!rd_raw(&r, &is_bin, &s, &len) || is_bin) return 0;
        int f = key_is(s, len, "v") ? F_V : key_is(s, len, "step") ? F_STEP : key_is(s, len, "actions") ? F_ACTIONS
              : key_is(s, len, "stride") ? F_STRIDE : key_is(s, len, "t_ns") ? F_TNS
              : key_is(s, len, "replay") ? F_REPLAY : key_is(s, len, "want_score") ? F_WANT
              : key_is(s, len, "alerted") ? F_ALERTED : 0;
        if (!f || (have & f)) return 0; /* an unknown or repeated key */
        have |= f;
        if (f == F_V || f == F_STEP || f == F_STRIDE) {
            if (!rd_int(&r, &v, &big, &kind, &nil) || kind != INT_SIGNED) return 0;
            if (f == F_V) { if (v != 1) return 0; }
            else if (v < 1) return 0;
            else if (f == F_STEP) c->step = v;
            else c->stride = v;
        } else if (f == F_TNS) {
            /* t_ns is an int64 (protocol.parse_chunk answers bad_field beyond it): decline */
            if (!rd_int(&r, &c->t_ns, &c->t_big, &c->t_kind, &nil) || c->t_kind == INT_UNSIGNED_BIG) return 0;
        } else if (f == F_REPLAY || f == F_WANT || f == F_ALERTED) {
            int b = rd_flag(&r);
            if (b < 0) return 0;
            if (f == F_REPLAY) c->replay = b;
            else if (f == F_WANT) c->want = b;
            else c->alerted = b;
        } else { /* actions */
            uint64_t m;
            int layout = -1, seen = 0;
            if (!rd_map(&r, &m) || m != 4) return 0;
            for (uint64_t j = 0; j < 4; j++) {
                if (!rd_raw(&r, &is_bin, &s, &len)) return 0;
                if (layout < 0) layout = is_bin;
                else if (layout != is_bin) return 0;
                int g = key_is(s, len, "__ndarray__") ? 1 : key_is(s, len, "dtype") ? 2 : key_is(s, len, "shape") ? 4
                      : key_is(s, len, "data") ? 8 : 0;
                if (!g || (seen & g)) return 0;
                seen |= g;
                if (g == 1) {
                    if (r.p >= r.end || *r.p++ != 0xc3) return 0;
                } else if (g == 2) {
                    if (!rd_raw(&r, &is_bin, &c->dtype, &c->dtype_len) || is_bin) return 0;
                } else if (g == 4) {
                    uint64_t k;
                    if (!rd_array(&r, &k) || k != 2) return 0;
                    for (int q = 0; q < 2; q++)
                        if (!rd_int(&r, &c->shape[q], &big, &kind, &nil) || kind != INT_SIGNED || c->shape[q] < 1) return 0;
                } else {
                    if (!rd_raw(&r, &is_bin, &c->data, &c->data_len) || !is_bin) return 0;
                }
            }
        }
    }
    if (r.p != r.end || (have & (F_V | F_STEP | F_ACTIONS | F_STRIDE)) != (F_V | F_STEP | F_ACTIONS | F_STRIDE))
        return 0;
    c->itemsize = key_is(c->dtype, c->dtype_len, "<f4") ? 4 : key_is(c->dtype, c->dtype_len, "<f8") ? 8 : 0;
    if (!c->itemsize || c->shape[0] > (1 << 20) || c->shape[1] > (1 << 20) ||
        (uint64_t)(c->shape[0] * c->shape[1] * c->itemsize) != c->data_len)
        return 0;
    for (int64_t i = 0; i < c->shape[0] * c->shape[1]; i++) { /* NaN fails the comparison too */
        double x;
        if (c->itemsize == 4) { float f; memcpy(&f, c->data + 4 * i, 4); x = f; }
        else memcpy(&x, c->data + 8 * i, 8);
        if (!(fabs(x) <= max_abs)) return 0;
    }
    return 1;
}

/* The chunk's t_ns as Python has it (an int, or None when absent or nil); new reference. */
static PyObject *t_ns_object(const Chunk *c) {
    if (c->t_kind == INT_SIGNED) return PyLong_FromLongLong(c->t_ns);
    Py_RETURN_NONE;
}

static PyObject *decode_chunk(PyObject *self, PyObject *args) {
#if PY_BIG_ENDIAN
    Py_RETURN_NONE; /* "<f4" data is read as little-endian: protocol.fast_chunk serves */
#endif
    Py_buffer buf;
    long long max_bytes;
    double max_abs;
    if (!PyArg_ParseTuple(args, "y*Ld", &buf, &max_bytes, &max_abs)) return NULL;
    PyObject *result = NULL;
    Chunk c;
    if (!parse_chunk(buf.buf, buf.len, max_bytes, max_abs, &c)) {
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    PyObject *tn = t_ns_object(&c);
    if (!tn) goto done;
    result = Py_BuildValue("(LLNOOOs#LLy#)", (long long)c.step, (long long)c.stride, tn, c.replay ? Py_True : Py_False,
                           c.want ? Py_True : Py_False, c.alerted ? Py_True : Py_False, (const char *)c.dtype, (Py_ssize_t)c.dtype_len,
                           (long long)c.shape[0], (long long)c.shape[1], (const char *)c.data, (Py_ssize_t)c.data_len);
done:
    PyBuffer_Release(&buf);
    return result;
}

/* ---- score_one: one chunk from its payload to its scored row ------------------------------------
 *
 * score_one(cache, max_bytes, max_abs, max_horizon, max_dim, weights, use_lstm, mean0, mean1, std0, std1,
 *           eps, acm_variant, time_variant, out, payload, slot, table, prev, h0, c0, now)
 * (what is the same at every call first, so that a functools.partial binds it once)
 * -> (step, stride, t_ns, dtype, h, d, data_offset, row) with row the chunk's RESULT_COLUMNS as a
 *    tuple of floats; or None: nothing written.
 *
 * The sidecar's latency path: a batch of one chunk of an open episode (slot), in the steady state.
 * It takes exactly what the engine's general path (Engine._take_chunk, then a round of one through
 * score_round) would accept and score the same way, or less: the common message (decode_chunk's
 * rules), not a replay nor marked alerted (whose alert the engine holds back), within max_horizon x max_dim, the episode's next step (step_col + 1, so
 * never step 0), its action dimension, and its previous chunk in `block` (block_id) of the same
 * (H, D). Anything else is None and the engine takes its general path, which answers errors. */
static PyObject *score_one(PyObject *self, PyObject *args) {
#if PY_BIG_ENDIAN
    Py_RETURN_NONE;
#endif
    PyObject *cache, *table, *prev, *weights, *h0o, *c0o, *outo, *blocks = NULL;
    Py_buffer buf;
    long long max_bytes;
    double max_abs, mean0, mean1, std0, std1, eps, now;
    long max_h, max_d, block_id;
    Py_ssize_t sl;
    int use_lstm, acm_variant, time_variant;
    if (!PyArg_ParseTuple(args, "OLdllO!pdddddiiOy*nOOOOd", &cache, &max_bytes, &max_abs, &max_h, &max_d, &PyTuple_Type,
                          &weights, &use_lstm, &mean0, &mean1, &std0, &std1, &eps, &acm_variant, &time_variant, &outo,
                          &buf, &sl, &table, &prev, &h0o, &c0o, &now))
        return NULL;
    PyObject *result = NULL;
    void *aligned = NULL; /* a copy of the chunk's values when they are misaligned in the message */
    Chunk c;
    Bufs B;
    Buf *pb;
    Cached *cached = PyCapsule_GetPointer(cache, "actprobe._round.cache");
    if (!cached) goto done;
    if (!parse_chunk(buf.buf, buf.len, max_bytes, max_abs, &c) || c.replay || c.alerted || c.shape[0] > max_h || c.shape[1] > max_d)
        goto not_common;
    /* the block of the episode's previous chunk (prev.blocks[prev.block[slot]]) */
    int ok = get_cached(&cached[N_W + P_BLOCK], prev, s_block, &pb, "i", 1, 0);
    if (ok < 0) goto done;
    if (!ok || sl < 0 || sl >= pb->v.shape[0]) goto not_common;
    block_id = ((const int32_t *)pb->v.buf)[sl];
    if (!(blocks = PyObject_GetAttr(prev, s_blocks))) goto done;
    if (!PyList_Check(blocks) || block_id < 0 || block_id >= PyList_GET_SIZE(blocks)) goto not_common;
    ok = round_buffers(cached, weights, table, prev, PyList_GET_ITEM(blocks, block_id), h0o, c0o, outo, 1, &B);
    if (ok < 0) goto done;
    if (!ok) goto not_common;
    Buf **t = B.t;
    const Py_ssize_t cap = t[T_H]->v.shape[1];
    const Py_ssize_t rows = t[P_DATA]->v.shape[0], HC = t[P_DATA]->v.shape[1], D = t[P_DATA]->v.shape[2];
    if (sl < 0 || sl >= cap) goto not_common;
    const int64_t *step_col = t[T_STEP]->v.buf;
    const int32_t *dim_col = t[T_DIM]->v.buf, *pblock = t[P_BLOCK]->v.buf, *prow = t[P_ROW]->v.buf;
    const double *timeout = t[T_TIMEOUT]->v.buf;
    if (c.step < 1 || c.step != step_col[sl] + 1 || dim_col[sl] != c.shape[1]) goto not_common;
    if (pblock[sl] != block_id || prow[sl] < 0 || prow[sl] >= rows || HC != c.shape[0] || D != c.shape[1])
        goto not_common;
    if (time_variant == 1 && !(timeout[sl] >= 2.0)) goto not_common;
    if (c.step > LONG_MAX || c.stride > LONG_MAX) goto not_common;

    /* The values sit just past the bin header, at whatever offset the message gives them (41 to 46
     * in common payloads), and score_chunks reads them as floats or doubles: a load through a
     * misaligned pointer is undefined (UBSan reported it). A misaligned block is read from an
     * aligned copy; the batched path's arrays are over bytes objects, which are aligned. */
    double stack[1024];
    const void *data = c.data;
    if ((uintptr_t)c.data % (uintptr_t)c.itemsize) {
        if ((size_t)c.data_len <= sizeof stack) {
            data = stack;
        } else if (!(data = aligned = PyMem_Malloc((size_t)c.data_len))) {
            PyErr_NoMemory();
            goto done;
        }
        memcpy((void *)data, c.data, (size_t)c.data_len);
    }
    long steps[1] = {(long)c.step}, strides[1] = {(long)c.stride}, slots[1] = {(long)sl};
    const void *cur[1] = {data};
    const char cur_f32[1] = {c.itemsize == 4};
    RoundArgs R;
    round_args(&R, &B, use_lstm, mean0, mean1, std0, std1, eps, acm_variant, time_variant, now);
    R.n = 1, R.steps = steps, R.strides = strides, R.slots = slots, R.cur = cur, R.cur_f32 = cur_f32;
    score_chunks(&R);
    PyObject *tn = t_ns_object(&c);
    if (!tn) goto done;
    const double *o = R.out;
    result = Py_BuildValue("(LLNs#LLn(dddddddd))", (long long)c.step, (long long)c.stride, tn, (const char *)c.dtype,
                           (Py_ssize_t)c.dtype_len, (long long)c.shape[0], (long long)c.shape[1],
                           (Py_ssize_t)(c.data - (const unsigned char *)buf.buf), o[0], o[1], o[2], o[3], o[4], o[5],
                           o[6], o[7]);
    goto done;
not_common:
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_Free(aligned);
    Py_XDECREF(blocks);
    PyBuffer_Release(&buf);
    return result;
}

/* ---- encode_score: a score reply's msgpack bytes ---------------------------------------------
 *
 * encode_score(robot, episode, step, p, p_max, alert, tau, model, t_ns, sidecar) -> bytes equal to
 * msgpack.packb(protocol.score_message(robot, episode, step, p, p_max, alert, tau, <model>, t_ns,
 * sidecar), use_bin_type=True), where `model` is the model map already packed (it is the same for
 * every reply). protocol.score_message is the definition: the key order below is its order, and
 * tests/test_compiled_round.py compares the bytes on random and edge-case values. */

static unsigned char *w_f64(unsigned char *o, double x) {
    uint64_t u;
    memcpy(&u, &x, 8);
    *o++ = 0xcb;
    return w_be(o, u, 8);
}

static PyObject *encode_score(PyObject *self, PyObject *args) {
    PyObject *robot, *episode, *t_ns, *sidecar, *alert_o;
    long long step;
    double p, p_max, tau;
    Py_buffer model;
    if (!PyArg_ParseTuple(args, "UULddOdy*OU", &robot, &episode, &step, &p, &p_max, &alert_o, &tau, &model, &t_ns,
                          &sidecar))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t nr, ne, ns;
    const char *r = PyUnicode_AsUTF8AndSize(robot, &nr), *e = r ? PyUnicode_AsUTF8AndSize(episode, &ne) : NULL,
               *sd = e ? PyUnicode_AsUTF8AndSize(sidecar, &ns) : NULL;
    int alert = sd ? PyObject_IsTrue(alert_o) : -1;
    int64_t tv = 0;
    uint64_t tu = 0;
    int t_kind = 0; /* 0 nil, 1 signed, 2 unsigned beyond int64 */
    if (alert < 0) goto done;
    if (nr > 0xffffffffLL || ne > 0xffffffffLL || ns > 0xffffffffLL) { /* beyond msgpack's str32, as packb */
        PyErr_SetString(PyExc_ValueError, "a string of the reply is too large for msgpack");
        goto done;
    }
    if (t_ns != Py_None) {
        if (!PyLong_Check(t_ns) || PyBool_Check(t_ns)) {
            PyErr_SetString(PyExc_TypeError, "t_ns must be an int or None");
            goto done;
        }
        int overflow;
        long long v = PyLong_AsLongLongAndOverflow(t_ns, &overflow);
        if (v == -1 && PyErr_Occurred()) goto done;
        if (!overflow) tv = v, t_kind = 1;
        else {
            tu = PyLong_AsUnsignedLongLong(t_ns); /* OverflowError beyond uint64, as msgpack raises */
            if (tu == (uint64_t)-1 && PyErr_Occurred()) goto done;
            t_kind = 2;
        }
    }
    result = PyBytes_FromStringAndSize(NULL, 160 + nr + ne + ns + model.len);
    if (!result) goto done;
    unsigned char *o0 = (unsigned char *)PyBytes_AS_STRING(result), *o = o0;
    *o++ = 0x8c; /* a map of 12 */
    o = W_KEY(o, "v"), *o++ = 0x01;
    o = W_KEY(o, "robot"), o = w_str(o, r, nr);
    o = W_KEY(o, "episode"), o = w_str(o, e, ne);
    o = W_KEY(o, "step"), o = w_int(o, step);
    o = W_KEY(o, "p"), o = w_f64(o, p);
    o = W_KEY(o, "p_max"), o = w_f64(o, p_max);
    o = W_KEY(o, "alert"), *o++ = alert ? 0xc3 : 0xc2;
    o = W_KEY(o, "tau"), o = w_f64(o, tau);
    o = W_KEY(o, "model"), memcpy(o, model.buf, model.len), o += model.len;
    o = W_KEY(o, "t_ns");
    if (t_kind == 1) o = w_int(o, tv);
    else if (t_kind == 2) *o++ = 0xcf, o = w_be(o, tu, 8);
    else *o++ = 0xc0;
    o = W_KEY(o, "status"), o = W_KEY(o, "ok");
    o = W_KEY(o, "sidecar"), o = w_str(o, sd, ns);
    if (_PyBytes_Resize(&result, o - o0) < 0) result = NULL;
done:
    PyBuffer_Release(&model);
    return result;
}

/* ---- count_objects: how many msgpack objects a payload holds, building none --------------------
 *
 * count_objects(payload, limit) -> int: protocol.count_objects (the definition) compiled. It
 * counts every object (map keys and values, array items, scalars, the outer one) and stops at the
 * (limit + 1)-th, returned as limit + 1; -1 when the payload is not exactly one msgpack object.
 * Why: a 1 MiB payload can hold a million objects, each a Python object the decoder would build. */

static PyObject *count_objects(PyObject *self, PyObject *args) {
    Py_buffer buf;
    long long limit;
    if (!PyArg_ParseTuple(args, "y*L", &buf, &limit)) return NULL;
    const unsigned char *p = buf.buf, *end = p + buf.len;
    long long count = 0, result = -1;
    uint64_t todo = 1; /* objects still to read: at most 2 * (2^32 - 1) per header, over at most limit headers */
    while (todo) {
        if (p >= end) goto done;
        unsigned b = *p++;
        if (++count > limit) { result = limit + 1; goto done; }
        todo--;
        if (b < 0x80 || b >= 0xe0 || b == 0xc0 || b == 0xc2 || b == 0xc3) continue;
        uint64_t len = 0;
        int size = 0, fixed = 0, per = 0;
        if (b < 0x90) len = b & 0x0f, per = 2;
        else if (b < 0xa0) len = b & 0x0f, per = 1;
        else if (b < 0xc0) len = b & 0x1f;
        else switch (b) {
            case 0xc4: case 0xd9: size = 1; break;
            case 0xc5: case 0xda: size = 2; break;
            case 0xc6: case 0xdb: size = 4; break;
            case 0xc7: size = 1, fixed = 1; break;
            case 0xc8: size = 2, fixed = 1; break;
            case 0xc9: size = 4, fixed = 1; break;
            case 0xca: case 0xce: case 0xd2: fixed = 4; break;
            case 0xcb: case 0xcf: case 0xd3: fixed = 8; break;
            case 0xcc: case 0xd0: fixed = 1; break;
            case 0xcd: case 0xd1: fixed = 2; break;
            case 0xd4: fixed = 2; break;
            case 0xd5: fixed = 3; break;
            case 0xd6: fixed = 5; break;
            case 0xd7: fixed = 9; break;
            case 0xd8: fixed = 17; break;
            case 0xdc: size = 2, per = 1; break;
            case 0xdd: size = 4, per = 1; break;
            case 0xde: size = 2, per = 2; break;
            case 0xdf: size = 4, per = 2; break;
            default: goto done; /* 0xc1: never used */
        }
        if (size) {
            if (end - p < size) goto done;
            for (int i = 0; i < size; i++) len = (len << 8) | p[i];
            p += size;
        }
        if (per) todo += per * len;
        else {
            if ((uint64_t)(end - p) < fixed + len) goto done;
            p += fixed + len;
        }
    }
    if (p == end) result = count;
done:
    PyBuffer_Release(&buf);
    return PyLong_FromLongLong(result);
}

static PyMethodDef methods[] = {
    {"new_cache", new_cache, METH_NOARGS, "A buffer cache for score_round (one per CompiledRound)."},
    {"score_round", score_round, METH_VARARGS,
     "Score a round of chunks of one shape in place (see sidecar/compiled_round.py)."},
    {"score_one", score_one, METH_VARARGS,
     "One chunk of an open episode decoded, checked and scored in place, or None (see sidecar/compiled_round.py)."},
    {"encode_score", encode_score, METH_VARARGS,
     "A score reply's msgpack bytes, as msgpack packs protocol.score_message (see sidecar/compiled_round.py)."},
    {"decode_chunk", decode_chunk, METH_VARARGS,
     "The common chunk message decoded in one pass, or None (see sidecar/compiled_round.py)."},
    {"count_objects", count_objects, METH_VARARGS,
     "How many msgpack objects a payload holds, up to limit + 1; -1 if malformed (see clients/protocol.py)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_round", "The sidecar's compiled scoring of a round.", -1,
                                    methods};

PyMODINIT_FUNC PyInit__round(void) {
#define INTERN(var, text) if (!(var = PyUnicode_InternFromString(text))) return NULL
    INTERN(s_actions, "actions");
    INTERN(s_step, "step");
    INTERN(s_stride, "stride");
    INTERN(s_slot, "slot");
    INTERN(s_h, "h");
    INTERN(s_c, "c");
    INTERN(s_p_max, "p_max");
    INTERN(s_p_last, "p_last");
    INTERN(s_alerted, "alerted");
    INTERN(s_first_alert, "first_alert");
    INTERN(s_step_col, "step");
    INTERN(s_dim, "dim");
    INTERN(s_chunks, "chunks");
    INTERN(s_last_seen, "last_seen");
    INTERN(s_emb_idx, "emb_idx");
    INTERN(s_timeout, "timeout");
    INTERN(s_tau, "tau");
    INTERN(s_block, "block");
    INTERN(s_row, "row");
    INTERN(s_blocks, "blocks");
#undef INTERN
    return PyModule_Create(&module);
}
