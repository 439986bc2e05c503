# Builds against an installed cranio through pkg-config:
#   PKG_CONFIG_PATH=<prefix>/lib/pkgconfig make            (here), or
#   PKG_CONFIG_PATH=... make -f path/to/examples/c/Makefile (into the current directory)
SRC_DIR := $(dir $(lastword $(MAKEFILE_LIST)))
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra -Werror -std=c99
cranio_c_example: $(SRC_DIR)main.c
	$(CC) $(CFLAGS) -o $@ $(SRC_DIR)main.c $$(pkg-config --cflags --libs cranio libpng)
clean:
	rm -f cranio_c_example
.PHONY: clean
