/*
 * dut: a servo controller under test for hdd-hil, in C, on the servo bus (docs/dut.md).
 *
 *   dut [COEFFS]         (default coeffs.txt beside the binary; `make` builds it)
 *
 * Environment (the launcher sets it with `hdd-hil run --controller external --dut-cmd ...`):
 *   HDD_HIL_BUS      udp_multicast:GROUP:PORT (the host-local bus) or socketcan:IFACE
 *   HDD_HIL_DATA_ID  the run's E2E data ID (1..65535)
 * The law (COEFFS, written by make_coeffs.py from the design layer): u = -F(z) C(z) y_m, C a PID
 * with a lead zero, F a low-pass, a doublet inverse and two notches, clipped at the amplifier
 * limit.  The reference is the track of the scenario (a hold: track 0).
 * Protocol: READY heartbeats every 100 ms until RunControl START; then one CurrentCommand per
 * PositionSample, RUNNING heartbeats; RunControl STOP (or SIGTERM): STOPPED heartbeat, exit 0.
 * Every frame is E2E checked (CRC-8 SAE J1850 over data ID, id, freshness, bytes 1..7; alive
 * counter) before it is used; a frame that does not check is dropped and counted.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <linux/can.h>
#include <math.h>
#include <net/if.h>
#include <netinet/in.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

enum { ID_RUN = 0x010, ID_CMD = 0x100, ID_POS = 0x110, ID_HB = 0x702 };
enum { READY = 1, RUNNING = 2, STOPPED = 3, RUN_START = 1, RUN_STOP = 2, NODE = 2 };
#define POS_LSB 1.52587890625e-11   /* m  (servo_bus.dbc) */
#define CUR_LSB 1e-9                /* A */

static uint8_t T8[256];             /* CRC-8 SAE J1850: poly 0x1D, init 0, no final xor */
static unsigned data_id;
static int udp, rx, tx, can_fd = -1;
static struct sockaddr_in dest;
static uint16_t own_port;
static volatile sig_atomic_t stop;
static long bad;

static void crc_table(void)
{
	for (int i = 0; i < 256; i++) {
		uint8_t c = (uint8_t)i;
		for (int b = 0; b < 8; b++)
			c = (uint8_t)(c & 0x80 ? (c << 1) ^ 0x1D : c << 1);
		T8[i] = c;
	}
}

/* the E2E CRC of an 8-byte frame of id `id`, freshness byte `fresh` (bytes 1..7 covered) */
static uint8_t crc(unsigned id, unsigned fresh, const uint8_t *d)
{
	uint8_t s = 0;
	const uint8_t pre[4] = {data_id & 0xFF, data_id >> 8, id & 0xFF, (id >> 8) & 0xFF};
	for (int i = 0; i < 4; i++)
		s = T8[s ^ pre[i]];
	s = T8[s ^ (fresh & 0xFF)];
	for (int i = 1; i < 8; i++)
		s = T8[s ^ d[i]];
	return s;
}

static int64_t now_ms(void)
{
	struct timespec t;
	clock_gettime(CLOCK_MONOTONIC, &t);
	return (int64_t)t.tv_sec * 1000 + t.tv_nsec / 1000000;
}

/* --- the bus: the host-local multicast bus (raw datagrams) or SocketCAN ----------------------- */
static int open_bus(const char *spec)
{
	if (strncmp(spec, "socketcan:", 10) == 0) {
		struct sockaddr_can a = {.can_family = AF_CAN};
		can_fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
		a.can_ifindex = (int)if_nametoindex(spec + 10);
		return can_fd < 0 || !a.can_ifindex || bind(can_fd, (struct sockaddr *)&a, sizeof(a)) < 0 ? -1 : 0;
	}
	char group[64];
	int port;
	if (sscanf(spec, "udp_multicast:%63[^:]:%d", group, &port) != 2)
		return -1;
	int one = 1, zero = 0;
	unsigned char ttl = 0;
	struct in_addr lo = {htonl(INADDR_LOOPBACK)};
	struct ip_mreq m;
	dest.sin_family = AF_INET;
	dest.sin_port = htons((uint16_t)port);
	if (inet_pton(AF_INET, group, &dest.sin_addr) != 1)
		return -1;
	rx = socket(AF_INET, SOCK_DGRAM, 0);
	tx = socket(AF_INET, SOCK_DGRAM, 0);
	setsockopt(rx, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
	setsockopt(rx, SOL_SOCKET, SO_REUSEPORT, &one, sizeof(one));
	setsockopt(rx, IPPROTO_IP, 49 /* IP_MULTICAST_ALL */, &zero, sizeof(zero));
	if (bind(rx, (struct sockaddr *)&dest, sizeof(dest)) < 0)
		return -1;
	m.imr_multiaddr = dest.sin_addr;
	m.imr_interface = lo;
	setsockopt(rx, IPPROTO_IP, IP_ADD_MEMBERSHIP, &m, sizeof(m));
	setsockopt(tx, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof(ttl));     /* never leaves the host */
	setsockopt(tx, IPPROTO_IP, IP_MULTICAST_IF, &lo, sizeof(lo));
	struct sockaddr_in me = {.sin_family = AF_INET, .sin_addr = lo};
	socklen_t len = sizeof(me);
	if (bind(tx, (struct sockaddr *)&me, sizeof(me)) < 0 || getsockname(tx, (struct sockaddr *)&me, &len) < 0)
		return -1;
	own_port = ntohs(me.sin_port);
	udp = 1;
	return 0;
}

static void send_frame(unsigned id, const uint8_t *d)
{
	if (!udp) {
		struct can_frame f = {.can_id = id, .can_dlc = 8};
		memcpy(f.data, d, 8);
		if (write(can_fd, &f, sizeof(f)) < 0)
			bad++;
		return;
	}
	uint8_t b[19] = {0xC1, own_port & 0xFF, own_port >> 8, id & 0xFF, (id >> 8) & 0xFF};
	memcpy(b + 11, d, 8);                     /* 0xC1, sender port, flagged id (u64 LE), data */
	sendto(tx, b, sizeof(b), 0, (struct sockaddr *)&dest, sizeof(dest));
}

/* the next frame within timeout_ms: its id (-1 none) and its 8 data bytes; not ours, classic only */
static int recv_frame(uint8_t *d, int timeout_ms)
{
	struct pollfd p = {.fd = udp ? rx : can_fd, .events = POLLIN};
	if (poll(&p, 1, timeout_ms) <= 0)
		return -1;
	if (!udp) {
		struct can_frame f;
		if (read(can_fd, &f, sizeof(f)) != sizeof(f) || f.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)
		    || f.can_dlc != 8)
			return -2;
		memcpy(d, f.data, 8);
		return (int)f.can_id;
	}
	uint8_t b[80];
	ssize_t n = recv(rx, b, sizeof(b), MSG_DONTWAIT);
	if (n != 19 || b[0] != 0xC1 || (b[1] | b[2] << 8) == own_port || b[7] | b[8] | b[9] | b[10] | b[6] >> 3)
		return -2;                            /* not a classic 8-byte frame of someone else's */
	memcpy(d, b + 11, 8);
	return b[3] | b[4] << 8 | b[5] << 16;
}

static uint8_t hb_counter;

static void heartbeat(int state, int64_t t0)
{
	uint8_t d[8] = {0, (uint8_t)((hb_counter++ & 0xF) | state << 4), 0, 0, 0};
	uint32_t up = (uint32_t)(now_ms() - t0);
	d[5] = up & 0xFF, d[6] = (up >> 8) & 0xFF, d[7] = (up >> 16) & 0xFF;
	d[0] = crc(ID_HB, 0, d);
	send_frame(ID_HB, d);
}

/* --- the law ------------------------------------------------------------------------------------ */
static double num[8], den[8], w[8], bq[8][5], bs[8][2], i_lim, rate;
static int nn, nd, nbq;

static int load(const char *path)
{
	FILE *f = fopen(path, "r");
	char line[512];
	if (!f)
		return -1;
	while (fgets(line, sizeof(line), f)) {
		char *p = line;
		if (!strncmp(p, "law ", 4)) {
			p += 4;
			for (char *t; (t = strtok(p, " \n")) && strcmp(t, "/"); p = NULL)
				num[nn++] = atof(t);
			for (char *t; (t = strtok(NULL, " \n")) && t[0] != '#';)
				den[nd++] = atof(t);
		} else if (!strncmp(p, "biquad ", 7) && nbq < 8) {
			double *c = bq[nbq++];
			sscanf(p + 7, "%lf %lf %lf %lf %lf", &c[0], &c[1], &c[2], &c[3], &c[4]);
		} else if (!strncmp(p, "current_limit_a ", 16)) {
			i_lim = atof(p + 16);
		} else if (!strncmp(p, "rate_hz ", 8)) {
			rate = atof(p + 8);
		}
	}
	fclose(f);
	return nn && nd && den[0] != 0.0 && i_lim > 0 ? 0 : -1;
}

/* u = -F(z) C(z) y: C in transposed direct form II (coefficients over den[0]), then each biquad */
static double law(double y)
{
	double x = -y, v = num[0] / den[0] * x + w[0];
	int n = nn > nd ? nn : nd;
	for (int i = 1; i < n; i++) {
		double b = i < nn ? num[i] / den[0] : 0.0, a = i < nd ? den[i] / den[0] : 0.0;
		w[i - 1] = b * x - a * v + (i < n - 1 ? w[i] : 0.0);
	}
	for (int s = 0; s < nbq; s++) {
		double *c = bq[s], o = c[0] * v + bs[s][0];
		bs[s][0] = c[1] * v - c[3] * o + bs[s][1];
		bs[s][1] = c[2] * v - c[4] * o;
		v = o;
	}
	return v > i_lim ? i_lim : v < -i_lim ? -i_lim : v;
}

static void on_term(int sig) { (void)sig; stop = 1; }

int main(int argc, char **argv)
{
	const char *bus = getenv("HDD_HIL_BUS"), *id = getenv("HDD_HIL_DATA_ID");
	char path[4096];
	const char *slash = strrchr(argv[0], '/');
	if (argc > 1)
		snprintf(path, sizeof(path), "%s", argv[1]);
	else if (slash)
		snprintf(path, sizeof(path), "%.*s/coeffs.txt", (int)(slash - argv[0]), argv[0]);
	else
		snprintf(path, sizeof(path), "coeffs.txt");
	crc_table();
	data_id = id ? (unsigned)strtoul(id, NULL, 0) : 0x5A5A;
	if (!bus || data_id < 1 || data_id > 65535 || open_bus(bus) < 0) {
		fprintf(stderr, "dut: HDD_HIL_BUS (udp_multicast:GROUP:PORT | socketcan:IFACE) and HDD_HIL_DATA_ID "
		                "(1..65535) must name a bus this host has (got %s, %s)\n", bus ? bus : "-", id ? id : "-");
		return 2;
	}
	if (load(path) < 0) {
		fprintf(stderr, "dut: %s: no law / current_limit_a in it (make_coeffs.py writes one)\n", path);
		return 2;
	}
	signal(SIGTERM, on_term);
	signal(SIGINT, on_term);
	mlockall(MCL_CURRENT | MCL_FUTURE);
	struct sched_param sp = {.sched_priority = 70};
	int fifo = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;   /* where permitted; it blocks, never spins */
	int64_t t0 = now_ms(), next_hb = 0;
	uint8_t d[8], out[8];
	int started = 0;
	long last = -1, answered = 0;
	while (!stop) {
		if (now_ms() >= next_hb) {
			heartbeat(started ? RUNNING : READY, t0);
			next_hb = now_ms() + 100;
		}
		int fid = recv_frame(d, 20);
		if (fid == ID_RUN) {
			if (crc(ID_RUN, 0, d) != d[0] || (d[2] && d[2] != NODE)) {
				bad++;
				continue;
			}
			if (d[1] >> 4 == RUN_START)
				started = 1;
			else if (d[1] >> 4 == RUN_STOP && started)
				break;
		} else if (fid == ID_POS) {
			unsigned seq = d[2] | d[3] << 8;
			long k = last < 0 ? (long)seq : last + (long)(int16_t)(uint16_t)(seq - (unsigned)last);
			if (crc(ID_POS, (unsigned)(k >> 16), d) != d[0] || ((d[1] ^ seq) & 0xF)) {
				bad++;
				continue;
			}
			if (k == last && answered)
				send_frame(ID_CMD, out);  /* sent again (lockstep: our answer was lost): the same answer */
			if (k <= last)
				continue;                 /* stale, or answered already */
			started = 1;
			last = k;
			int32_t raw;
			memcpy(&raw, d + 4, 4);
			double u = law(raw * POS_LSB) / CUR_LSB;
			int32_t r = u >= 2147483647.0 ? INT32_MAX : u <= -2147483648.0 ? INT32_MIN : (int32_t)lrint(u);
			out[1] = (uint8_t)((k & 0xF) | 3 << 4);       /* counter, mode 3 = track following */
			out[2] = seq & 0xFF, out[3] = seq >> 8;
			memcpy(out + 4, &r, 4);
			out[0] = crc(ID_CMD, (unsigned)(k >> 16), out);
			send_frame(ID_CMD, out);
			answered++;
		} else if (fid >= 0 && fid != ID_CMD && fid != 0x701) {
			bad++;
		}
	}
	heartbeat(STOPPED, t0);
	fprintf(stderr, "dut: %ld samples answered, %ld frames dropped (E2E), %s, %s law of %d biquads at %g Hz\n",
	        answered, bad, fifo ? "SCHED_FIFO 70" : "SCHED_OTHER", path, nbq, rate);
	return 0;
}
