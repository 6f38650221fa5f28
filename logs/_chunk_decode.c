/* The log reader's inner loop in compiled code: the messages of one decompressed MCAP chunk,
 * walked and decoded in one call (actprobe.logs._chunk_decode).
 *
 * Why: offline training and scoring read every chunk record of a log, and the pure-Python walk
 * (logs/reader.py: a struct call per record header, a bytes copy and ~15 Python operations per
 * protobuf chunk record, an ndarray per chunk) cost ~10 us per record, more than the features
 * and the network together.
 *
 * What it does and does not do: walk(...) takes the records of one chunk from `pos` and handles
 * only the common ones: a message on a channel that is not wanted (skipped, nothing decoded),
 * and a protobuf chunk record laid out the way the sidecar writes it (logs/chunk_proto.py's
 * fast path, with the stored dtype equal to the chunk's dtype). At the first record that is
 * anything else (a channel or schema record, a message of another encoding, a message on an
 * undefined channel, any record that is short, cut or laid out otherwise) it stops and returns
 * its position: logs/reader.py handles that record in Python, which stays the definition of
 * every result and every error, and calls again after it. tests/test_chunk_decode.py holds the
 * two paths to the same records and errors (valid logs, thousands of corruptions).
 *
 * Each chunk record becomes the dict chunk_proto.decode_chunk returns; the actions of a run of
 * records of one (dtype, H, D) are copied into one bytes object, and the Python callable
 * `make_views` turns it into the run's (H, D) arrays (read-only, like frombuffer on bytes) in one
 * numpy call: an ndarray per record from C would cost ~1 us each, a view of a stacked array 0.2.
 *
 * walk_groups(...) is the same walk for the episode loader (logs/episodes.py): the chunk records
 * come back by episode, each episode's steps, strides and arrays in lists, with the order of the
 * records, so the loader takes an episode that just continues in one piece (~2.5 us a record of
 * Python before) and gives every other record to its record-by-record path, the definition.
 *
 * Built by pip on install (setup.py, an optional extension: without a C compiler the package
 * installs without it and the reader takes the Python path). Plain C, no numpy headers. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define OP_MESSAGE 0x05
#define KIND_UNDEFINED 0 /* no channel record seen: Python raises */
#define KIND_SKIP 1      /* defined, not wanted */
#define KIND_PYTHON 2    /* wanted, decoded in Python (JSON, msgpack, ...) */
#define KIND_CHUNK 3     /* wanted, the protobuf chunk record */
#define MAX_ACTION_BYTES 16383 /* a two-byte varint length: the fast path's limit */

/* 2: walk_groups' tuples end with the step-0 records' t_ns (zeros) */
#define CHUNK_DECODE_API 2

static PyObject *s_robot, *s_episode, *s_step, *s_actions, *s_stride, *s_t_ns, *s_replay;

static inline uint64_t rd_u64(const unsigned char *p) {
    uint64_t v;
    memcpy(&v, p, 8);
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
    v = __builtin_bswap64(v);
#endif
    return v;
}

static inline uint32_t rd_u32(const unsigned char *p) {
    uint32_t v;
    memcpy(&v, p, 4);
#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_BIG_ENDIAN__
    v = __builtin_bswap32(v);
#endif
    return v;
}

static inline uint16_t rd_u16(const unsigned char *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

/* A run of chunk records of one (stored dtype, H, D) whose actions are not placed yet. */
typedef struct {
    int code; /* 0: float32, 1: float64; -1: no run */
    uint32_t h, d;
    Py_ssize_t n, cap;
    Py_ssize_t *offsets; /* where each record's action bytes start in the chunk's data */
    PyObject **dicts;    /* borrowed: each is also held by the output (a dict, or a group's actions list) */
    Py_ssize_t *slots;   /* -1: dicts[i] is a record dict (its "actions"); else the index in the list */
} Run;

/* Put the run's actions in place: one bytes object, one make_views call, one view per dict. */
static int flush(Run *run, const unsigned char *data, PyObject *make_views) {
    if (run->n == 0) return 0;
    Py_ssize_t each = (Py_ssize_t)run->h * run->d * (run->code ? 8 : 4);
    PyObject *blob = PyBytes_FromStringAndSize(NULL, each * run->n);
    if (!blob) return -1;
    char *out = PyBytes_AS_STRING(blob);
    for (Py_ssize_t i = 0; i < run->n; i++) memcpy(out + i * each, data + run->offsets[i], (size_t)each);
    PyObject *views = PyObject_CallFunction(make_views, "Ninii", blob, run->code, run->n, (int)run->h, (int)run->d);
    if (!views) return -1;
    if (!PyList_Check(views) || PyList_GET_SIZE(views) != run->n) {
        Py_DECREF(views);
        PyErr_SetString(PyExc_RuntimeError, "make_views must return a list with one array per record");
        return -1;
    }
    for (Py_ssize_t i = 0; i < run->n; i++) {
        PyObject *view = PyList_GET_ITEM(views, i);
        if (run->slots[i] < 0) {
            if (PyDict_SetItem(run->dicts[i], s_actions, view) < 0) {
                Py_DECREF(views);
                return -1;
            }
        } else {
            Py_INCREF(view);
            PyList_SetItem(run->dicts[i], run->slots[i], view); /* steals view, releases the None */
        }
    }
    Py_DECREF(views);
    run->n = 0;
    return 0;
}

static int run_push(Run *run, Py_ssize_t offset, PyObject *dict, Py_ssize_t slot) {
    if (run->n == run->cap) {
        Py_ssize_t cap = run->cap ? run->cap * 2 : 256;
        Py_ssize_t *o = PyMem_Realloc(run->offsets, (size_t)cap * sizeof(Py_ssize_t));
        if (!o) return (PyErr_NoMemory(), -1);
        run->offsets = o;
        PyObject **d = PyMem_Realloc(run->dicts, (size_t)cap * sizeof(PyObject *));
        if (!d) return (PyErr_NoMemory(), -1);
        run->dicts = d;
        Py_ssize_t *sl = PyMem_Realloc(run->slots, (size_t)cap * sizeof(Py_ssize_t));
        if (!sl) return (PyErr_NoMemory(), -1);
        run->slots = sl;
        run->cap = cap;
    }
    run->offsets[run->n] = offset;
    run->dicts[run->n] = dict;
    run->slots[run->n] = slot;
    run->n++;
    return 0;
}

static void run_free(Run *run) {
    PyMem_Free(run->offsets);
    PyMem_Free(run->dicts);
    PyMem_Free(run->slots);
}

/* A UTF-8 string, reusing the previous one when the bytes are the same (a log repeats the same
 * robot and episode names record after record). NULL with no exception set: not valid UTF-8. */
static PyObject *name(const unsigned char *p, Py_ssize_t n, PyObject **last) {
    if (*last && PyUnicode_IS_COMPACT_ASCII(*last) && PyUnicode_GET_LENGTH(*last) == n &&
        memcmp(PyUnicode_DATA(*last), p, (size_t)n) == 0) {
        Py_INCREF(*last);
        return *last;
    }
    PyObject *s = PyUnicode_DecodeUTF8((const char *)p, n, "strict");
    if (!s) {
        if (PyErr_ExceptionMatches(PyExc_UnicodeDecodeError)) PyErr_Clear();
        return NULL;
    }
    Py_XDECREF(*last);
    Py_INCREF(s);
    *last = s;
    return s;
}

/* The fields of a chunk record in chunk_proto.decode_chunk's fast-path layout. Returns 1 and
 * fills the outputs, or 0 when the record is anything else (Python decodes it). */
typedef struct {
    uint64_t step, stride;
    int64_t t_ns;
    int has_t_ns, replay, code;
    uint32_t h, d;
    Py_ssize_t actions; /* offset of the action bytes from the payload's start */
    Py_ssize_t robot, robot_n, episode, episode_n;
} Fields;

static int parse_chunk(const unsigned char *b, Py_ssize_t n, Fields *f) {
    if (n < 36) return 0; /* the head (35 bytes) and one more: Python reads b[35] */
    if (b[0] != 0x19 || b[9] != 0x41 || b[18] != 0x50 || b[20] != 0x22 || b[21] != 0x08 || b[30] != 0x2A ||
        b[31] != 0x03)
        return 0;
    f->step = rd_u64(b + 1);
    f->stride = rd_u64(b + 10);
    f->replay = b[19] != 0;
    f->h = rd_u32(b + 22);
    f->d = rd_u32(b + 26);
    if (b[32] != '<' || b[33] != 'f') return 0;
    int want = b[34] == '4' ? 0 : b[34] == '8' ? 1 : -1; /* "<f2" (stored as f4) is left to Python */
    Py_ssize_t pos = 35;
    f->has_t_ns = 0;
    if (b[pos] == 0x49) {
        if (n < 44) return 0;
        f->t_ns = (int64_t)rd_u64(b + 36);
        f->has_t_ns = 1;
        pos = 44;
    }
    if (pos + 1 >= n) return 0;
    unsigned tag = b[pos];
    Py_ssize_t length = b[pos + 1];
    if (length < 0x80) {
        pos += 2;
    } else {
        if (pos + 2 >= n || b[pos + 2] >= 0x80) return 0;
        length = (length & 0x7F) | ((Py_ssize_t)b[pos + 2] << 7);
        pos += 3;
    }
    int stored = tag == 0x32 ? 0 : tag == 0x3A ? 1 : -1;
    if (stored < 0 || stored != want || f->h == 0 || f->d == 0) return 0;
    if ((uint64_t)f->h * f->d > MAX_ACTION_BYTES || (Py_ssize_t)((uint64_t)f->h * f->d * (stored ? 8 : 4)) != length)
        return 0;
    if (pos + length > n) return 0;
    f->code = stored;
    f->actions = pos;
    pos += length;
    if (pos + 1 >= n || b[pos] != 0x0A || b[pos + 1] >= 0x80) return 0;
    f->robot_n = b[pos + 1];
    f->robot = pos + 2;
    pos += 2 + f->robot_n;
    if (pos + 1 >= n || b[pos] != 0x12 || b[pos + 1] >= 0x80) return 0;
    f->episode_n = b[pos + 1];
    f->episode = pos + 2;
    if (pos + 2 + f->episode_n != n) return 0;
    return 1;
}

/* The next chunk record of a walk from *pos. walk and walk_groups both read records through it,
 * so both stop at the same records. Records of KIND_SKIP channels are passed over. At a chunk
 * record in the fast-path layout it fills *m (the message record after its opcode and length),
 * *b (the chunk message), *end (the next record's position), f, *robot and *episode (new
 * references), and returns 1. It returns 0 where the compiled walk stops, with *pos at the
 * record left to Python, and -1 on a Python error. */
static int next_chunk(const unsigned char *buf, Py_ssize_t total, const unsigned char *kind, Py_ssize_t *pos,
                      const unsigned char **m, const unsigned char **b, Py_ssize_t *end, Fields *f,
                      PyObject **robot, PyObject **episode, PyObject **last_robot, PyObject **last_episode) {
    while (*pos < total) {
        Py_ssize_t at = *pos;
        if (total - at < 9 || buf[at] != OP_MESSAGE) return 0;
        uint64_t length = rd_u64(buf + at + 1);
        if (length < 22 || length > (uint64_t)(total - at - 9)) return 0;
        const unsigned char *msg = buf + at + 9;
        int k = kind[rd_u16(msg)];
        if (k == KIND_SKIP) {
            *pos = at + 9 + (Py_ssize_t)length;
            continue;
        }
        if (k != KIND_CHUNK) return 0;
        const unsigned char *body = msg + 22;
        if (!parse_chunk(body, (Py_ssize_t)length - 22, f)) return 0;
        PyObject *r = name(body + f->robot, f->robot_n, last_robot);
        if (!r) return PyErr_Occurred() ? -1 : 0;
        PyObject *e = name(body + f->episode, f->episode_n, last_episode);
        if (!e) {
            Py_DECREF(r);
            return PyErr_Occurred() ? -1 : 0;
        }
        *m = msg, *b = body, *end = at + 9 + (Py_ssize_t)length, *robot = r, *episode = e;
        return 1;
    }
    return 0;
}

/* walk(data, pos, kinds, topic, record_type, make_views) -> (items, pos)
 *
 * data: the chunk's records (a buffer); pos: where to start; kinds: 65,536 bytes, the KIND_ of
 * each channel id; topic: the chunk records' topic (str); record_type: None for (topic, dict)
 * items, else called as record_type(topic, log_time, publish_time, dict), which must keep that
 * dict (its "actions" are set after the call, when the run is flushed: reader.Record does); make_views(blob,
 * code, n, h, d) -> a list of n (h, d) arrays over blob (code 0: float32, 1: float64).
 * Returns the items decoded and the position of the first record left to Python (len(data)
 * when none). */
static PyObject *walk(PyObject *self, PyObject *args) {
    PyObject *data_obj, *kinds_obj, *topic, *record_type, *make_views;
    Py_ssize_t pos;
    if (!PyArg_ParseTuple(args, "OnOUOO", &data_obj, &pos, &kinds_obj, &topic, &record_type, &make_views)) return NULL;
    Py_buffer data, kinds;
    if (PyObject_GetBuffer(data_obj, &data, PyBUF_SIMPLE) < 0) return NULL;
    if (PyObject_GetBuffer(kinds_obj, &kinds, PyBUF_SIMPLE) < 0) {
        PyBuffer_Release(&data);
        return NULL;
    }
    PyObject *items = NULL, *last_robot = NULL, *last_episode = NULL;
    Run run = {-1, 0, 0, 0, 0, NULL, NULL, NULL};
    if (kinds.len != 65536) {
        PyErr_SetString(PyExc_ValueError, "kinds must be 65,536 bytes");
        goto fail;
    }
    if (!(items = PyList_New(0))) goto fail;
    const unsigned char *buf = data.buf, *kind = kinds.buf;
    Py_ssize_t total = data.len;
    if (pos < 0) pos = total; /* nothing to do: Python's own checks apply */
    for (;;) {
        const unsigned char *m, *b;
        Py_ssize_t end;
        Fields f;
        PyObject *robot, *episode;
        int got = next_chunk(buf, total, kind, &pos, &m, &b, &end, &f, &robot, &episode, &last_robot, &last_episode);
        if (got < 0) goto fail;
        if (got == 0) break;
        if (run.code != f.code || run.h != f.h || run.d != f.d) {
            if (flush(&run, buf, make_views) < 0) {
                Py_DECREF(robot);
                Py_DECREF(episode);
                goto fail;
            }
            run.code = f.code, run.h = f.h, run.d = f.d;
        }
        PyObject *dict = PyDict_New(), *v;
        if (!dict) {
            Py_DECREF(robot);
            Py_DECREF(episode);
            goto fail;
        }
        int bad = PyDict_SetItem(dict, s_robot, robot) < 0;
        Py_DECREF(robot);
        bad = bad || PyDict_SetItem(dict, s_episode, episode) < 0;
        Py_DECREF(episode);
#define SET(key, expr) \
    if (!bad) { v = (expr); bad = !v || PyDict_SetItem(dict, key, v) < 0; Py_XDECREF(v); }
        SET(s_step, PyLong_FromUnsignedLongLong(f.step));
        bad = bad || PyDict_SetItem(dict, s_actions, Py_None) < 0; /* in its place; set by flush */
        SET(s_stride, PyLong_FromUnsignedLongLong(f.stride));
        if (f.has_t_ns) {
            SET(s_t_ns, PyLong_FromLongLong(f.t_ns));
        } else {
            bad = bad || PyDict_SetItem(dict, s_t_ns, Py_None) < 0;
        }
        bad = bad || PyDict_SetItem(dict, s_replay, f.replay ? Py_True : Py_False) < 0;
#undef SET
        PyObject *item = NULL;
        if (!bad) {
            if (record_type == Py_None) {
                item = PyTuple_Pack(2, topic, dict);
            } else {
                PyObject *lt = PyLong_FromUnsignedLongLong(rd_u64(m + 6));
                PyObject *pt = lt ? PyLong_FromUnsignedLongLong(rd_u64(m + 14)) : NULL;
                if (pt) item = PyObject_CallFunctionObjArgs(record_type, topic, lt, pt, dict, NULL);
                Py_XDECREF(lt);
                Py_XDECREF(pt);
            }
        }
        if (!item || PyList_Append(items, item) < 0 || run_push(&run, (b - buf) + f.actions, dict, -1) < 0) {
            Py_XDECREF(item);
            Py_DECREF(dict);
            goto fail; /* each failure above set its exception (run_push: MemoryError) */
        }
        Py_DECREF(item);
        Py_DECREF(dict); /* the item holds it */
        pos = end;
    }
    if (flush(&run, buf, make_views) < 0) goto fail;
    run_free(&run);
    Py_XDECREF(last_robot);
    Py_XDECREF(last_episode);
    PyBuffer_Release(&data);
    PyBuffer_Release(&kinds);
    return Py_BuildValue("Nn", items, pos);
fail:
    run_free(&run);
    Py_XDECREF(last_robot);
    Py_XDECREF(last_episode);
    Py_XDECREF(items);
    PyBuffer_Release(&data);
    PyBuffer_Release(&kinds);
    return NULL;
}

/* ---- walk_groups: the same records, each episode's chunk records of one call in one piece ---- */

/* One episode's (robot, episode) chunk records of one call, in file order. While `plain` (steps
 * first, first + 1, ... and none a replay) its steps and replay flags are implied and not built;
 * the first record that breaks that makes them explicit lists. */
typedef struct {
    PyObject *robot, *episode;     /* owned */
    uint64_t first, last;
    PyObject *steps, *replays;     /* owned lists; NULL while plain */
    PyObject *strides, *actions;   /* owned lists (actions: None until the run is flushed) */
    PyObject *zeros;               /* owned list: the t_ns (or None) of each step-0 record; NULL until one */
} Group;

typedef struct {
    Group *g;
    Py_ssize_t n, cap;
    int32_t *order; /* each record's group, in file order */
    Py_ssize_t records, order_cap;
} Groups;

static void groups_free(Groups *gs) {
    for (Py_ssize_t i = 0; i < gs->n; i++) {
        Group *g = &gs->g[i];
        Py_XDECREF(g->robot);
        Py_XDECREF(g->episode);
        Py_XDECREF(g->steps);
        Py_XDECREF(g->replays);
        Py_XDECREF(g->strides);
        Py_XDECREF(g->actions);
        Py_XDECREF(g->zeros);
    }
    PyMem_Free(gs->g);
    PyMem_Free(gs->order);
}

/* The group of (robot, episode): the last one used, else looked up in `index`, else a new one.
 * -1 on error. */
static Py_ssize_t group_of(Groups *gs, PyObject *index, Py_ssize_t last, PyObject *robot, PyObject *episode) {
    if (last >= 0 && gs->g[last].robot == robot && gs->g[last].episode == episode) return last;
    PyObject *key = PyTuple_Pack(2, robot, episode);
    if (!key) return -1;
    PyObject *found = PyDict_GetItemWithError(index, key);
    if (found) {
        Py_DECREF(key);
        return PyLong_AsSsize_t(found);
    }
    if (PyErr_Occurred() || gs->n >= INT32_MAX) {
        Py_DECREF(key);
        if (!PyErr_Occurred()) PyErr_NoMemory();
        return -1;
    }
    if (gs->n == gs->cap) {
        Py_ssize_t cap = gs->cap ? gs->cap * 2 : 16;
        Group *g = PyMem_Realloc(gs->g, (size_t)cap * sizeof(Group));
        if (!g) {
            Py_DECREF(key);
            PyErr_NoMemory();
            return -1;
        }
        gs->g = g;
        gs->cap = cap;
    }
    Group *g = &gs->g[gs->n];
    memset(g, 0, sizeof(Group));
    gs->n++; /* from here groups_free releases what it holds */
    Py_INCREF(robot);
    Py_INCREF(episode);
    g->robot = robot, g->episode = episode;
    g->strides = PyList_New(0);
    g->actions = PyList_New(0);
    PyObject *at = PyLong_FromSsize_t(gs->n - 1);
    int bad = !g->strides || !g->actions || !at || PyDict_SetItem(index, key, at) < 0;
    Py_XDECREF(at);
    Py_DECREF(key);
    return bad ? -1 : gs->n - 1;
}

/* Add one record to its group; 0, or -1 on error. */
static int group_add(Group *g, const Fields *f) {
    Py_ssize_t n = PyList_GET_SIZE(g->actions);
    if (!g->steps && (f->replay || (n > 0 && (g->last == UINT64_MAX || f->step != g->last + 1)))) {
        /* no longer plain: make the implied steps and flags explicit */
        if (!(g->steps = PyList_New(n)) || !(g->replays = PyList_New(n))) return -1;
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *step = PyLong_FromUnsignedLongLong(g->first + (uint64_t)i);
            if (!step) return -1;
            PyList_SET_ITEM(g->steps, i, step);
            Py_INCREF(Py_False);
            PyList_SET_ITEM(g->replays, i, Py_False);
        }
    }
    if (n == 0) g->first = f->step;
    g->last = f->step;
    if (f->step == 0) { /* a step 0 is told apart from a copy of it by its t_ns (the episode loader) */
        if (!g->zeros && !(g->zeros = PyList_New(0))) return -1;
        PyObject *t = f->has_t_ns ? PyLong_FromLongLong(f->t_ns) : (Py_INCREF(Py_None), Py_None);
        int failed = !t || PyList_Append(g->zeros, t) < 0;
        Py_XDECREF(t);
        if (failed) return -1;
    }
    PyObject *v = PyLong_FromUnsignedLongLong(f->stride);
    int bad = !v || PyList_Append(g->strides, v) < 0;
    Py_XDECREF(v);
    if (bad || PyList_Append(g->actions, Py_None) < 0) return -1;
    if (g->steps) {
        v = PyLong_FromUnsignedLongLong(f->step);
        bad = !v || PyList_Append(g->steps, v) < 0;
        Py_XDECREF(v);
        if (bad || PyList_Append(g->replays, f->replay ? Py_True : Py_False) < 0) return -1;
    }
    return 0;
}

/* walk_groups(data, pos, kinds, make_views) -> (groups, order, pos)
 *
 * The records walk(...) takes from `pos`, and it stops where walk stops, but its chunk records
 * come back by episode: groups is a list of (robot, episode, first step, steps, strides,
 * replays, actions, zeros) in order of each episode's first record, steps and replays None when
 * the steps are first, first + 1, ... and none is a replay, zeros the t_ns (None when absent) of
 * each step-0 record, None when there is none; order (bytes, int32 native) is the group
 * of each record in file order, so a reader can take them back in that order. Each group's
 * action arrays are what walk gives (views over one bytes object per run of one shape). */
static PyObject *walk_groups(PyObject *self, PyObject *args) {
    PyObject *data_obj, *kinds_obj, *make_views;
    Py_ssize_t pos;
    if (!PyArg_ParseTuple(args, "OnOO", &data_obj, &pos, &kinds_obj, &make_views)) return NULL;
    Py_buffer data, kinds;
    if (PyObject_GetBuffer(data_obj, &data, PyBUF_SIMPLE) < 0) return NULL;
    if (PyObject_GetBuffer(kinds_obj, &kinds, PyBUF_SIMPLE) < 0) {
        PyBuffer_Release(&data);
        return NULL;
    }
    PyObject *index = NULL, *out = NULL, *last_robot = NULL, *last_episode = NULL;
    Run run = {-1, 0, 0, 0, 0, NULL, NULL, NULL};
    Groups gs = {NULL, 0, 0, NULL, 0, 0};
    Py_ssize_t last = -1;
    if (kinds.len != 65536) {
        PyErr_SetString(PyExc_ValueError, "kinds must be 65,536 bytes");
        goto fail;
    }
    if (!(index = PyDict_New())) goto fail;
    const unsigned char *buf = data.buf, *kind = kinds.buf;
    Py_ssize_t total = data.len;
    if (pos < 0) pos = total;
    for (;;) { /* next_chunk: the same stops as walk */
        const unsigned char *m, *b;
        Py_ssize_t end;
        Fields f;
        PyObject *robot, *episode;
        int got = next_chunk(buf, total, kind, &pos, &m, &b, &end, &f, &robot, &episode, &last_robot, &last_episode);
        if (got < 0) goto fail;
        if (got == 0) break;
        Py_ssize_t at = group_of(&gs, index, last, robot, episode);
        Py_DECREF(robot);
        Py_DECREF(episode);
        if (at < 0) goto fail;
        last = at;
        if (run.code != f.code || run.h != f.h || run.d != f.d) {
            if (flush(&run, buf, make_views) < 0) goto fail;
            run.code = f.code, run.h = f.h, run.d = f.d;
        }
        Group *g = &gs.g[at];
        if (group_add(g, &f) < 0) goto fail;
        if (run_push(&run, (b - buf) + f.actions, g->actions, PyList_GET_SIZE(g->actions) - 1) < 0) goto fail;
        if (gs.records == gs.order_cap) {
            Py_ssize_t cap = gs.order_cap ? gs.order_cap * 2 : 256;
            int32_t *o = PyMem_Realloc(gs.order, (size_t)cap * sizeof(int32_t));
            if (!o) {
                PyErr_NoMemory();
                goto fail;
            }
            gs.order = o;
            gs.order_cap = cap;
        }
        gs.order[gs.records++] = (int32_t)at;
        pos = end;
    }
    if (flush(&run, buf, make_views) < 0) goto fail;
    if (!(out = PyList_New(gs.n))) goto fail;
    for (Py_ssize_t i = 0; i < gs.n; i++) {
        Group *g = &gs.g[i];
        PyObject *t = Py_BuildValue("OOKOOOOO", g->robot, g->episode, (unsigned long long)g->first,
                                    g->steps ? g->steps : Py_None, g->strides, g->replays ? g->replays : Py_None,
                                    g->actions, g->zeros ? g->zeros : Py_None);
        if (!t) goto fail;
        PyList_SET_ITEM(out, i, t);
    }
    PyObject *order = PyBytes_FromStringAndSize((const char *)gs.order, gs.records * (Py_ssize_t)sizeof(int32_t));
    if (!order) goto fail;
    run_free(&run);
    groups_free(&gs);
    Py_DECREF(index);
    Py_XDECREF(last_robot);
    Py_XDECREF(last_episode);
    PyBuffer_Release(&data);
    PyBuffer_Release(&kinds);
    return Py_BuildValue("NNn", out, order, pos);
fail:
    run_free(&run);
    groups_free(&gs);
    Py_XDECREF(index);
    Py_XDECREF(out);
    Py_XDECREF(last_robot);
    Py_XDECREF(last_episode);
    PyBuffer_Release(&data);
    PyBuffer_Release(&kinds);
    return NULL;
}

static PyMethodDef methods[] = {
    {"walk", walk, METH_VARARGS, "Decode the common messages of one MCAP chunk (see logs/reader.py)."},
    {"walk_groups", walk_groups, METH_VARARGS,
     "The same as walk, with the chunk records grouped by episode (see logs/reader.py)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_chunk_decode",
                                    "The log reader's compiled walk over one chunk's messages.", -1, methods};

PyMODINIT_FUNC PyInit__chunk_decode(void) {
#define INTERN(var, text) if (!(var = PyUnicode_InternFromString(text))) return NULL
    INTERN(s_robot, "robot");
    INTERN(s_episode, "episode");
    INTERN(s_step, "step");
    INTERN(s_actions, "actions");
    INTERN(s_stride, "stride");
    INTERN(s_t_ns, "t_ns");
    INTERN(s_replay, "replay");
#undef INTERN
    PyObject *m = PyModule_Create(&module);
    /* what walk_groups gives (logs/reader.py checks it: a build left from before is not used) */
    if (m && PyModule_AddIntConstant(m, "API", CHUNK_DECODE_API) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
