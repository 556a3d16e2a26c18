# The example controller under test (docs/dut.md): `make`, then
#   hdd-hil run --controller external --dut-cmd examples/c_dut/dut --scenario runout
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra
dut: dut.c
	$(CC) $(CFLAGS) -o $@ $< -lm
coeffs.txt: make_coeffs.py
	python3 make_coeffs.py --out $@
clean:
	rm -f dut
.PHONY: clean
