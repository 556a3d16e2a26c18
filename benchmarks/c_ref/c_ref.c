/*
 * c_ref: a minimal C plant/controller pair over the servo loop's transport, the
 * reference the Python loop is held to (benchmarks/c_vs_python.py, issue 14 part 5).
 *
 *   c_ref GROUP PORT RATE_HZ DURATION_S RECORDS_FILE [PLANT_CORE CONTROLLER_CORE [MODE]]
 *
 * Transport: as bridge/bus.py's HostLocalMulticastBus - IPv4 multicast, TTL 0, the group
 * joined on loopback and sent through it (IP_MULTICAST_IF 127.0.0.1), the receive socket
 * bound to GROUP:PORT with IP_MULTICAST_ALL off, each process sending from its own
 * 127.0.0.1 socket and dropping the datagrams whose source is that socket.  Nothing
 * leaves the host.  Payloads are the servo frames' 8 bytes (seq u16, value i32, two
 * bytes), raw: no python-can message, no msgpack.
 *
 * fork(): the controller is the child, the plant the parent, each pinned to its core,
 * both busy-polling (recvfrom MSG_DONTWAIT in a loop, clock_gettime CLOCK_MONOTONIC).
 * Timing rules are those of rt_plant/emulator.py's realtime loop (docs/realtime.md):
 *   tick k at t0 + k T; the plant spins to it, sends sample k, polls until command k
 *   or tick k+1; no command k by then is a deadline miss (a late command for an earlier
 *   sample, newer than the last applied, is applied in the period it arrives in; older
 *   ones are stale).  A datagram read after tick k+1 belongs to the next period.  Slip:
 *   a gap of more than T/2 in the plant's own loop (it lost the CPU) moves the grid on by
 *   the gap.  Round trip = command arrival - the moment the spin for tick k returned.
 * The controller answers every sample; when one arrives more than a period after its last
 * send (it lost the CPU), it reads on while newer samples are queued and answers only the
 * newest (rt_controller/node.py's catch-up).  Stopped (SIGTERM from the plant after its
 * last period), it counts the samples still queued as received and not answered.
 *
 * MODE (the 8th argument, default spin) is how both processes wait, as the Python nodes'
 * --wait does (docs/realtime.md, "Waiting"):
 *   spin   the above: busy-polling the whole period at normal priority;
 *   sleep  SCHED_FIFO 80 held (when permitted), and each process sleeps
 *          (clock_nanosleep, absolute) a quarter of every period right after its send, never
 *          closer than SPIN_US (20 us) to its next event, then polls.  Every datagram is read
 *          with its kernel receive time (SO_TIMESTAMPNS, recvmsg), so the plant judges and
 *          applies each command by its arrival, not by when it read it (a read after the next
 *          tick of a command that arrived before it is on time), and the controller anchors
 *          its next wake a period after the last sample's arrival; after SPIN_US past that it
 *          blocks in poll() (woken by the frame).  The slip rule covers the plant's send, its
 *          wake and its polls as the Python plant's does.
 * Both modes drop their own datagrams in the kernel (a socket filter on the UDP source
 * port), as HostLocalMulticastBus does.  Each process's CPU duty (thread CPU time over the
 * loop's wall time) is reported.
 *
 * Records (RECORDS_FILE, little-endian int64): n, then grid[n], tick[n], arrival[n]
 * (-1 never), slip[n], miss[n]; the plant's and controller's counters on stdout as JSON.
 * Statistics are computed by the benchmark with the same code as the Python run's.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <linux/filter.h>
#include <poll.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#ifndef IP_MULTICAST_ALL
#define IP_MULTICAST_ALL 49
#endif

static inline int64_t now_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static int64_t cpu_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
	return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* --- the wait mode (MODE sleep) --- */
static int sleep_mode;             /* 0: spin, 1: sleep under SCHED_FIFO */
static int fifo_ok;                /* SCHED_FIFO granted */
static int64_t spin_ns = 20000;    /* poll this close to the next event */
static double sleep_share = 0.25;  /* sleep this share of every period after the send */
static int64_t rt_offset;          /* CLOCK_REALTIME - CLOCK_MONOTONIC, for the kernel's receive times */

static void sleep_until(int64_t t)
{
	if (t <= now_ns())
		return;
	struct timespec ts = {t / 1000000000LL, t % 1000000000LL};
	while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
		;
}

static void enter_fifo(void)
{
	struct sched_param sp = {.sched_priority = 80};
	fifo_ok = sched_setscheduler(0, SCHED_FIFO | SCHED_RESET_ON_FORK, &sp) == 0;
}

static void read_offset(void)
{
	struct timespec r, m;
	clock_gettime(CLOCK_REALTIME, &r);
	clock_gettime(CLOCK_MONOTONIC, &m);
	rt_offset = ((int64_t)r.tv_sec - m.tv_sec) * 1000000000LL + (r.tv_nsec - m.tv_nsec);
}

struct bus {
	int rx, tx;
	struct sockaddr_in dest, own;
};

static int open_bus(struct bus *b, const char *group, int port)
{
	struct ip_mreq mreq;
	int one = 1, zero = 0;
	unsigned char ttl = 0, loop = 1;
	struct in_addr lo;
	socklen_t len = sizeof(b->own);

	memset(b, 0, sizeof(*b));
	lo.s_addr = htonl(INADDR_LOOPBACK);
	b->dest.sin_family = AF_INET;
	b->dest.sin_port = htons(port);
	if (inet_pton(AF_INET, group, &b->dest.sin_addr) != 1)
		return -1;
	b->rx = socket(AF_INET, SOCK_DGRAM, 0);
	b->tx = socket(AF_INET, SOCK_DGRAM, 0);
	if (b->rx < 0 || b->tx < 0)
		return -1;
	setsockopt(b->rx, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
	setsockopt(b->rx, SOL_SOCKET, SO_REUSEPORT, &one, sizeof(one));
	setsockopt(b->rx, IPPROTO_IP, IP_MULTICAST_ALL, &zero, sizeof(zero));
	if (bind(b->rx, (struct sockaddr *)&b->dest, sizeof(b->dest)) < 0)
		return -1;
	mreq.imr_multiaddr = b->dest.sin_addr;
	mreq.imr_interface = lo;
	if (setsockopt(b->rx, IPPROTO_IP, IP_ADD_MEMBERSHIP, &mreq, sizeof(mreq)) < 0)
		return -1;
	int rcvbuf = 4 << 20;  /* as the Python nodes: a stalled node loses nothing */
	if (setsockopt(b->rx, SOL_SOCKET, SO_RCVBUFFORCE, &rcvbuf, sizeof(rcvbuf)) < 0)
		setsockopt(b->rx, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof(rcvbuf));
	if (setsockopt(b->tx, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof(ttl)) < 0 ||
	    setsockopt(b->tx, IPPROTO_IP, IP_MULTICAST_LOOP, &loop, sizeof(loop)) < 0 ||
	    setsockopt(b->tx, IPPROTO_IP, IP_MULTICAST_IF, &lo, sizeof(lo)) < 0)
		return -1;
	b->own.sin_family = AF_INET;
	b->own.sin_addr = lo;
	b->own.sin_port = 0;
	if (bind(b->tx, (struct sockaddr *)&b->own, sizeof(b->own)) < 0)
		return -1;
	if (getsockname(b->tx, (struct sockaddr *)&b->own, &len) < 0)
		return -1;
	/* own datagrams dropped by the kernel: a filter on the UDP source port (at offset 0) */
	struct sock_filter code[] = {
		{0x28, 0, 0, 0},                            /* ldh [0]: the source port */
		{0x15, 0, 1, ntohs(b->own.sin_port)},       /* jeq #port ? drop : accept */
		{0x06, 0, 0, 0},
		{0x06, 0, 0, 0xFFFFFFFF},
	};
	struct sock_fprog prog = {.len = 4, .filter = code};
	setsockopt(b->rx, SOL_SOCKET, SO_ATTACH_FILTER, &prog, sizeof(prog));
	setsockopt(b->rx, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof(one));
	return 0;
}

/* One datagram if there is one, with its kernel receive time on CLOCK_MONOTONIC (*t_arr; the read
 * time where the kernel gave none): its length, -1 none. */
static inline int poll_bus_ts(struct bus *b, unsigned char *buf, int size, int64_t *t_arr)
{
	struct sockaddr_in src;
	char cbuf[64];
	struct iovec iov = {buf, (size_t)size};
	struct msghdr mh;
	for (;;) {
		memset(&mh, 0, sizeof(mh));
		mh.msg_name = &src;
		mh.msg_namelen = sizeof(src);
		mh.msg_iov = &iov;
		mh.msg_iovlen = 1;
		mh.msg_control = cbuf;
		mh.msg_controllen = sizeof(cbuf);
		ssize_t r = recvmsg(b->rx, &mh, MSG_DONTWAIT);
		if (r < 0)
			return -1;
		if (src.sin_port == b->own.sin_port && src.sin_addr.s_addr == b->own.sin_addr.s_addr)
			continue;
		*t_arr = -1;
		for (struct cmsghdr *cm = CMSG_FIRSTHDR(&mh); cm; cm = CMSG_NXTHDR(&mh, cm))
			if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SO_TIMESTAMPNS) {
				struct timespec ts;
				memcpy(&ts, CMSG_DATA(cm), sizeof(ts));
				*t_arr = (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec - rt_offset;
			}
		if (*t_arr < 0)
			*t_arr = now_ns();
		return (int)r;
	}
}

/* One datagram if there is one: its length (-1: none), dropping our own. */
static inline int poll_bus(struct bus *b, unsigned char *buf, int size)
{
	struct sockaddr_in src;
	socklen_t sl;
	for (;;) {
		sl = sizeof(src);
		ssize_t r = recvfrom(b->rx, buf, size, MSG_DONTWAIT, (struct sockaddr *)&src, &sl);
		if (r < 0)
			return -1;
		if (src.sin_port == b->own.sin_port && src.sin_addr.s_addr == b->own.sin_addr.s_addr)
			continue;
		return (int)r;
	}
}

static inline void put_frame(unsigned char *p, unsigned seq, int32_t value, unsigned char a, unsigned char c)
{
	p[0] = seq & 0xFF;
	p[1] = (seq >> 8) & 0xFF;
	memcpy(p + 2, &value, 4);  /* x86-64: little-endian, as the codec */
	p[6] = a;
	p[7] = c;
}

static void pin(int core)
{
	cpu_set_t set;
	CPU_ZERO(&set);
	CPU_SET(core, &set);
	if (sched_setaffinity(0, sizeof(set), &set) < 0)
		perror("c_ref: sched_setaffinity");
}

static volatile sig_atomic_t stop_flag;
static void on_term(int sig) { (void)sig; stop_flag = 1; }

static int controller(struct bus *b, double period_ns, int ready_fd, int result_fd)
{
	unsigned char buf[64], out[8];
	long received = 0, sent = 0, skipped = 0, bad = 0;
	int64_t last_tx = 0, t_k = 0, wake = 0, block_at = 0, slept = 0;
	int64_t idle = (int64_t)(sleep_share * period_ns);
	double x = 0.0;               /* a one-state controller: something to compute */
	char c = 1;
	struct pollfd pfd = {.fd = b->rx, .events = POLLIN};
	if (write(ready_fd, &c, 1) != 1)
		return 1;
	if (sleep_mode)
		enter_fifo();
	int64_t c0 = cpu_ns(), w0 = now_ns();
	while (!stop_flag) {
		int r;
		if (sleep_mode) {
			if (wake > slept) {       /* sleep a share of the period after the send */
				sleep_until(wake < last_tx + idle ? wake : last_tx + idle);
				slept = wake;
			}
			r = poll_bus_ts(b, buf, sizeof(buf), &t_k);
			if (r < 0) {
				if (now_ns() >= block_at)
					poll(&pfd, 1, 20);       /* late: block until the frame comes */
				continue;
			}
		} else {
			r = poll_bus(b, buf, sizeof(buf));
			if (r < 0)
				continue;
		}
		int64_t t_rx = now_ns();
		if (!sleep_mode)
			t_k = t_rx;
		if (r != 8) { bad++; continue; }
		received++;
		unsigned seq = buf[0] | (buf[1] << 8);
		int32_t y;
		memcpy(&y, buf + 2, 4);
		if (last_tx && (t_rx - last_tx > (int64_t)period_ns || t_rx - t_k > (int64_t)period_ns)) {
			/* catch-up after a stall */
			for (;;) {
				x = 0.999 * x + 1e-3 * (double)y;               /* step this sample */
				int r2 = poll_bus(b, buf, sizeof(buf));
				if (r2 < 0)
					break;
				if (r2 != 8) { bad++; continue; }
				received++;
				skipped++;                                      /* superseded: not sent */
				seq = buf[0] | (buf[1] << 8);
				memcpy(&y, buf + 2, 4);
			}
		}
		x = 0.999 * x + 1e-3 * (double)y;
		int32_t u = (int32_t)(-0.5 * (double)y - x);
		put_frame(out, seq, u, 3, 0);
		sendto(b->tx, out, 8, 0, (struct sockaddr *)&b->dest, sizeof(b->dest));
		last_tx = now_ns();
		sent++;
		wake = t_k + (int64_t)period_ns - spin_ns;    /* the next sample: a period after this one arrived */
		block_at = t_k + (int64_t)period_ns + spin_ns;
	}
	double duty = (double)(cpu_ns() - c0) / (double)(now_ns() - w0);
	for (int r; (r = poll_bus(b, buf, sizeof(buf))) >= 0;) {   /* count what came after the last answer */
		if (r == 8)
			received++, skipped++;
		else
			bad++;
	}
	char text[256];
	int n = snprintf(text, sizeof(text),
	                 "\"controller\": {\"received\": %ld, \"sent\": %ld, \"skipped\": %ld, \"bad\": %ld, "
	                 "\"cpu_duty\": %.4f, \"fifo\": %s}",
	                 received, sent, skipped, bad, duty, fifo_ok ? "true" : "false");
	if (write(result_fd, text, n) != n)
		return 1;
	return 0;
}

int main(int argc, char **argv)
{
	if (argc != 6 && argc != 8 && argc != 9) {
		fprintf(stderr, "usage: %s GROUP PORT RATE_HZ DURATION_S RECORDS_FILE [PLANT_CORE CONTROLLER_CORE [spin|sleep]]\n",
		        argv[0]);
		return 2;
	}
	if (argc == 9) {
		if (strcmp(argv[8], "sleep") == 0)
			sleep_mode = 1;
		else if (strcmp(argv[8], "spin") != 0) {
			fprintf(stderr, "c_ref: mode %s: spin or sleep\n", argv[8]);
			return 2;
		}
	}
	const char *group = argv[1];
	int port = atoi(argv[2]);
	double rate = atof(argv[3]), duration = atof(argv[4]);
	const char *records = argv[5];
	int pcore = argc >= 8 ? atoi(argv[6]) : -1, ccore = argc >= 8 ? atoi(argv[7]) : -1;
	if (port <= 0 || port > 65535 || !(rate > 0) || !(duration > 0)) {
		fprintf(stderr, "c_ref: bad port, rate or duration\n");
		return 2;
	}
	double T = 1e9 / rate;
	long n = (long)(rate * duration + 0.5);
	int ready[2], result[2];
	if (pipe(ready) < 0 || pipe(result) < 0) {
		perror("c_ref: pipe");
		return 1;
	}
	signal(SIGTERM, on_term);
	pid_t child = fork();
	if (child < 0) {
		perror("c_ref: fork");
		return 1;
	}
	if (child == 0) {
		struct bus cb;
		if (ccore >= 0)
			pin(ccore);
		if (open_bus(&cb, group, port) < 0) {
			perror("c_ref: controller bus");
			_exit(1);
		}
		mlockall(MCL_CURRENT | MCL_FUTURE);
		if (sleep_mode)
			read_offset();
		_exit(controller(&cb, T, ready[1], result[1]));
	}
	struct bus b;
	if (pcore >= 0)
		pin(pcore);
	if (open_bus(&b, group, port) < 0) {
		perror("c_ref: plant bus");
		kill(child, SIGTERM);
		return 1;
	}
	int64_t *rec = malloc(sizeof(int64_t) * (size_t)(5 * n + 1));
	if (!rec) {
		kill(child, SIGTERM);
		return 1;
	}
	memset(rec, 0xFF, sizeof(int64_t) * (size_t)(5 * n + 1));   /* touch every page: -1 */
	mlockall(MCL_CURRENT | MCL_FUTURE);
	int64_t *A_grid = rec + 1, *A_tick = A_grid + n, *A_arr = A_tick + n, *A_slip = A_arr + n, *A_miss = A_slip + n;
	for (long i = 0; i < n; i++) {
		A_slip[i] = 0;
		A_miss[i] = 0;
	}
	rec[0] = n;
	char c;
	if (read(ready[0], &c, 1) != 1) {
		fprintf(stderr, "c_ref: controller did not start\n");
		return 1;
	}
	unsigned char buf[64], out[8], carry[64];
	int carry_len = -1;
	int64_t t_carry = 0;
	int64_t slip_ns = (int64_t)(T / 2);
	long misses = 0, late = 0, stale = 0, on_time = 0, received = 0, slips = 0, bad = 0;
	int64_t slipped = 0;
	long last_applied = -1;
	double y = 0.0, u_hold = 0.0;
	/* warm-up: every path once */
	for (int i = 0; i < 100; i++) {
		now_ns();
		poll_bus(&b, buf, sizeof(buf));
	}
	int64_t idle = (int64_t)(sleep_share * T);
	if (sleep_mode) {
		enter_fifo();
		read_offset();
	}
	int64_t c0 = cpu_ns(), w0 = now_ns();
	int64_t t0 = now_ns() + 20000000LL;
	for (long k = 0; k < n; k++) {
		int64_t grid = t0 + (int64_t)(k * T), nxt;
		int64_t now;
		if (sleep_mode)
			sleep_until(grid - spin_ns);
		while ((now = now_ns()) < grid)
			;
		put_frame(out, (unsigned)k, (int32_t)(y * 65536.0), 1, 0);
		sendto(b.tx, out, 8, 0, (struct sockaddr *)&b.dest, sizeof(b.dest));
		int64_t t_sent = now_ns();
		A_grid[k] = grid;
		/* slip: the plant's own gaps over T/2 pause its clock (tick, send, wake, polls); a frame
		 * that arrived in such a gap arrived, in virtual time, when it began */
		int64_t sh_g = 0, sh_end = 0;
		int64_t g = now - grid;
		if (g > slip_ns) {
			t0 += g; grid += g; t_carry += g;
			A_slip[k] = g; slips++; slipped += g;
		}
		nxt = t0 + (int64_t)((k + 1) * T);
		g = t_sent - now;
		if (g > slip_ns) {
			t0 += g; grid += g; nxt += g;
			A_slip[k] += g; slips++; slipped += g; sh_g = g; sh_end = t_sent;
		}
		int64_t t_p = t_sent, t_a = 0;
		if (sleep_mode) {                   /* a quarter period asleep, never closer than spin to the tick */
			int64_t t_w = t_sent + idle < nxt - spin_ns ? t_sent + idle : nxt - spin_ns;
			if (t_w > t_sent)
				sleep_until(t_w);
			else
				t_w = t_sent;
			t_p = now_ns();
			g = t_p - t_w;
			if (g > slip_ns) {
				t0 += g; grid += g; nxt += g;
				A_slip[k] += g; slips++; slipped += g; sh_g += g; sh_end = t_p;
			}
		}
		int stepped = 0, pend = 0;
		long pj = -1;
		double pu = 0.0;
		for (;;) {
			int r;
			if (carry_len < 0) {
				r = sleep_mode ? poll_bus_ts(&b, buf, sizeof(buf), &t_a) : poll_bus(&b, buf, sizeof(buf));
				if (r < 0 || !sleep_mode) {
					int64_t t = now_ns();
					g = t - t_p;
					t_p = t;
					if (!sleep_mode)
						t_a = t;
					if (g > slip_ns) {
						t0 += g; grid += g; nxt += g;
						A_slip[k] += g; slips++; slipped += g;
						if (sleep_mode) { sh_g += g; sh_end = t; }
					}
					if (r < 0) {
						if (t >= nxt)
							break;
						continue;
					}
				}
				if (t_a < sh_end)
					t_a = t_a + sh_g < sh_end ? t_a + sh_g : sh_end;
			} else {
				r = carry_len;
				memcpy(buf, carry, (size_t)r);
				t_a = t_carry;
				carry_len = -1;
			}
			if (t_a >= nxt) {               /* arrived after this period: the next one's */
				memcpy(carry, buf, (size_t)r);
				carry_len = r;
				t_carry = t_a;
				break;
			}
			if (r != 8) { bad++; continue; }
			received++;
			unsigned seq = buf[0] | (buf[1] << 8);
			int32_t raw;
			memcpy(&raw, buf + 2, 4);
			long age = (long)((k - (long)seq) & 0xFFFF);
			if (age == 0) {
				A_arr[k] = t_a;
				y = 0.9 * y + 1e-9 * (double)raw;   /* the plant's "step" */
				u_hold = raw;
				last_applied = k;
				stepped = 1;
				on_time++;
				break;
			}
			long j = k - age;
			if (age < 0x8000 && j > last_applied && (!pend || j > pj)) {   /* late, and newer */
				if (j >= 0 && A_arr[j] < 0)
					A_arr[j] = t_a;
				pend = 1;
				pj = j;
				pu = raw;
			} else {
				stale++;
			}
		}
		A_tick[k] = now;
		if (!stepped) {
			misses++;
			A_miss[k] = 1;
			if (pend) {
				u_hold = pu;
				last_applied = pj;
				late++;
			}
			y = 0.9 * y + 1e-9 * u_hold;
		}
	}
	double duty = (double)(cpu_ns() - c0) / (double)(now_ns() - w0);
	if (fifo_ok) {
		struct sched_param sp0 = {.sched_priority = 0};
		sched_setscheduler(0, SCHED_OTHER, &sp0);
	}
	kill(child, SIGTERM);
	char ctext[256] = "\"controller\": null";
	ssize_t m = read(result[0], ctext, sizeof(ctext) - 1);
	if (m > 0)
		ctext[m] = 0;
	int status = 0;
	waitpid(child, &status, 0);
	FILE *f = fopen(records, "wb");
	if (!f || fwrite(rec, sizeof(int64_t), (size_t)(5 * n + 1), f) != (size_t)(5 * n + 1)) {
		perror("c_ref: records");
		return 1;
	}
	fclose(f);
	printf("{\"rate_hz\": %.6f, \"samples\": %ld, \"deadline_misses\": %ld, \"late_applied\": %ld, "
	       "\"on_time\": %ld, \"stale\": %ld, \"bad\": %ld, \"commands_received\": %ld, \"plant_slips\": %ld, "
	       "\"plant_slipped_ms\": %.3f, \"plant_core\": %d, \"controller_core\": %d, \"mode\": \"%s\", "
	       "\"plant_cpu_duty\": %.4f, \"plant_fifo\": %s, %s}\n",
	       rate, n, misses, late, on_time, stale, bad, received, slips, slipped / 1e6, pcore, ccore,
	       sleep_mode ? "sleep" : "spin", duty, fifo_ok ? "true" : "false", ctext);
	return WIFEXITED(status) && WEXITSTATUS(status) == 0 ? 0 : 1;
}
