/* msgpack writers shared by the compiled codecs (clients/_wire.c, sidecar/_round.c): big-endian
 * bytes and ints in the form msgpack-python packs them, so that compiled and Python encoders give
 * the same bytes (each file's tests compare them). */
#ifndef ACTPROBE_MSGPACK_WRITE_H
#define ACTPROBE_MSGPACK_WRITE_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

static inline unsigned char *w_be(unsigned char *o, uint64_t v, int n) {
    for (int i = n - 1; i >= 0; i--) o[i] = (unsigned char)(v & 0xff), v >>= 8;
    return o + n;
}

/* an int as msgpack-python packs it: the shortest form, unsigned for x >= 0 */
static inline unsigned char *w_int(unsigned char *o, int64_t x) {
    if (x >= 0) {
        uint64_t u = (uint64_t)x;
        if (u < 128) *o++ = (unsigned char)u;
        else if (u < 256) *o++ = 0xcc, *o++ = (unsigned char)u;
        else if (u < 65536) *o++ = 0xcd, o = w_be(o, u, 2);
        else if (u <= 0xffffffffULL) *o++ = 0xce, o = w_be(o, u, 4);
        else *o++ = 0xcf, o = w_be(o, u, 8);
    } else if (x >= -32) *o++ = (unsigned char)(int8_t)x;
    else if (x >= -128) *o++ = 0xd0, *o++ = (unsigned char)(int8_t)x;
    else if (x >= -32768) *o++ = 0xd1, o = w_be(o, (uint64_t)(uint16_t)(int16_t)x, 2);
    else if (x >= -2147483648LL) *o++ = 0xd2, o = w_be(o, (uint64_t)(uint32_t)(int32_t)x, 4);
    else *o++ = 0xd3, o = w_be(o, (uint64_t)x, 8);
    return o;
}

/* a str of n bytes (its UTF-8 already checked by the caller), in the shortest head; n < 2**32
 * (the callers refuse longer ones, as msgpack-python does) */
static inline unsigned char *w_str(unsigned char *o, const char *s, size_t n) {
    if (n < 32) *o++ = (unsigned char)(0xa0 | n);
    else if (n < 256) *o++ = 0xd9, *o++ = (unsigned char)n;
    else if (n < 65536) *o++ = 0xda, o = w_be(o, (uint64_t)n, 2);
    else *o++ = 0xdb, o = w_be(o, (uint64_t)n, 4);
    memcpy(o, s, n);
    return o + n;
}

/* a map key written from a string literal */
#define W_KEY(o, lit) w_str(o, lit, sizeof(lit) - 1)

#endif
