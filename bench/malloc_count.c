/* A counting malloc, per thread, for locating heap allocations at native speed.
 *
 *   gcc -O2 -shared -fPIC -o /tmp/libmcount.so bench/malloc_count.c
 *   PYTHONMALLOC=malloc LD_PRELOAD=/tmp/libmcount.so python your_probe.py
 *
 * In the probe: get = ctypes.CDLL(None).dstr_mallocs; get.restype = ctypes.c_long; then
 * get() before and after N calls of a code path is the calling thread's malloc/calloc/realloc
 * count. bench/alloc.py (valgrind DHAT) gives the figures; this finds where they come from.
 */
#define _GNU_SOURCE
#include <stddef.h>

extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);

static __thread long count = 0;

void *malloc(size_t n) { count++; return __libc_malloc(n); }
void *calloc(size_t a, size_t b) { count++; return __libc_calloc(a, b); }
void *realloc(void *p, size_t n) { count++; return __libc_realloc(p, n); }
long dstr_mallocs(void) { return count; }
