/* A minimal C client of the jtrav hazard server, written from docs/protocol.md alone (POSIX sockets,
 * C99). It sends one 8-bit grey frame and writes the float16 hazard it gets back.
 *
 *   cc -O2 -o hazard_client hazard_client.c
 *   ./hazard_client HOST PORT WIDTH HEIGHT frame.u8 hazard.f16                       (version 1)
 *   ./hazard_client HOST PORT WIDTH HEIGHT frame.u8 hazard.f16 range.f32 [QW QX QY QZ] (version 2)
 *
 * frame.u8 holds WIDTH x HEIGHT bytes, row by row; hazard.f16 receives WIDTH x HEIGHT IEEE halves,
 * little-endian, in the same order. range.f32 (for a model trained on stereo geometry channels)
 * holds WIDTH x HEIGHT little-endian IEEE floats, the stereo range in metres (NaN or <= 0: none);
 * QW QX QY QZ the rover's attitude quaternion (without it the rover is taken as level). Exit status
 * 0 on OK, 3 when the server answers with an error (its status and message are printed), 1 on any
 * other failure.
 */
#include <arpa/inet.h>
#include <netdb.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

static void put_u16(uint8_t *p, uint16_t v) { p[0] = v & 0xff; p[1] = v >> 8; }
static void put_u32(uint8_t *p, uint32_t v) { for (int i = 0; i < 4; i++) p[i] = (v >> (8 * i)) & 0xff; }
static uint32_t get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static int send_all(int fd, const uint8_t *buf, size_t n) {
    while (n > 0) {
        ssize_t k = send(fd, buf, n, 0);
        if (k <= 0) return -1;
        buf += k; n -= (size_t)k;
    }
    return 0;
}

static int recv_all(int fd, uint8_t *buf, size_t n) {
    while (n > 0) {
        ssize_t k = recv(fd, buf, n, 0);
        if (k <= 0) return -1;
        buf += k; n -= (size_t)k;
    }
    return 0;
}

static void put_f32(uint8_t *p, float v) { uint32_t u; memcpy(&u, &v, 4); put_u32(p, u); }

int main(int argc, char **argv) {
    if (argc != 7 && argc != 8 && argc != 12) {
        fprintf(stderr, "usage: %s HOST PORT WIDTH HEIGHT frame.u8 hazard.f16 [range.f32 [QW QX QY QZ]]\n", argv[0]);
        return 1;
    }
    uint32_t w = (uint32_t)strtoul(argv[3], NULL, 10), h = (uint32_t)strtoul(argv[4], NULL, 10);
    size_t n = (size_t)w * h;
    int v2 = argc > 7;                           /* a range plane: version 2, 24 more header bytes */
    size_t head = v2 ? 48 : 24, range_bytes = v2 ? 4 * n : 0;
    uint8_t *frame = malloc(head + n + range_bytes);
    FILE *f = fopen(argv[5], "rb");
    if (!frame || !f || fread(frame + head, 1, n, f) != n) { fprintf(stderr, "cannot read %s\n", argv[5]); return 1; }
    fclose(f);
    if (v2) {   /* the range file is already little-endian float32, row by row: it follows the pixels as is */
        FILE *r = fopen(argv[7], "rb");
        if (!r || fread(frame + head + n, 1, range_bytes, r) != range_bytes) {
            fprintf(stderr, "cannot read %s\n", argv[7]); return 1;
        }
        fclose(r);
        frame[24] = 1;                             /* range_type: float32 metres */
        frame[25] = argc == 12;                    /* attitude: the quaternion below is given */
        put_u16(frame + 26, 0);                    /* reserved */
        put_u32(frame + 28, (uint32_t)range_bytes);
        float q[4] = {1.0f, 0.0f, 0.0f, 0.0f};     /* w, x, y, z */
        for (int i = 0; argc == 12 && i < 4; i++) q[i] = strtof(argv[8 + i], NULL);
        for (int i = 0; i < 4; i++) put_f32(frame + 32 + 4 * i, q[i]);
    }

    memcpy(frame, "JTRQ", 4);          /* magic */
    put_u16(frame + 4, v2 ? 2 : 1);    /* version */
    frame[6] = 1;                      /* pixel_type: uint8 */
    frame[7] = 1;                      /* reply_format: float16 */
    put_u32(frame + 8, 12345);         /* request_id */
    put_u32(frame + 12, w);
    put_u32(frame + 16, h);
    put_u32(frame + 20, (uint32_t)n);  /* payload_bytes */

    struct addrinfo hints = {0}, *ai;
    hints.ai_socktype = SOCK_STREAM;
    if (getaddrinfo(argv[1], argv[2], &hints, &ai) != 0) { fprintf(stderr, "bad address\n"); return 1; }
    int fd = socket(ai->ai_family, ai->ai_socktype, ai->ai_protocol);
    if (fd < 0 || connect(fd, ai->ai_addr, ai->ai_addrlen) != 0) { perror("connect"); return 1; }
    freeaddrinfo(ai);
    if (send_all(fd, frame, head + n + range_bytes) != 0) { perror("send"); return 1; }

    uint8_t rep[32];
    if (recv_all(fd, rep, 32) != 0 || memcmp(rep, "JTRP", 4) != 0) { fprintf(stderr, "bad reply\n"); return 1; }
    uint8_t status = rep[6];
    uint32_t rid = get_u32(rep + 8), payload = get_u32(rep + 20), msg_len = get_u32(rep + 28);
    uint8_t *body = malloc(payload + msg_len + 1);
    if (!body || recv_all(fd, body, payload + msg_len) != 0) { fprintf(stderr, "short reply\n"); return 1; }
    close(fd);
    if (status != 0) {
        body[payload + msg_len] = 0;
        fprintf(stderr, "server status %u (request %u): %s\n", status, rid, (char *)body + payload);
        return 3;
    }
    if (rid != 12345 || payload != 2 * n) { fprintf(stderr, "unexpected reply header\n"); return 1; }
    FILE *o = fopen(argv[6], "wb");
    if (!o || fwrite(body, 1, payload, o) != payload) { fprintf(stderr, "cannot write %s\n", argv[6]); return 1; }
    fclose(o);
    return 0;
}
