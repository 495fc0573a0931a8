/* Instruction counting for the unicorn runner of fracjoint embed (host code, loaded with
 * ctypes and registered as unicorn's block hook): each translation block adds the Thumb
 * instructions it holds, read from a prefix table of instruction starts over the code, and
 * the blocks at fje_step's entry and at its return address mark the steps. */
#include <stdint.h>

typedef struct {
    uint64_t base;            /* address of halfword 0 of the table */
    uint64_t halfwords;       /* the table has halfwords + 1 entries */
    const uint32_t *prefix;   /* instruction starts before each halfword */
    uint64_t entry, ret;      /* fje_step's entry, the return address of its call */
    uint64_t total;           /* instructions so far */
    uint64_t *marks;          /* total at each entry and each return */
    uint64_t nmarks, capacity;
    uint64_t outside;         /* blocks outside the table (none in a sound run) */
} fje_counter;

void fje_count_block(void *uc, uint64_t address, uint32_t size, void *user);

void fje_count_block(void *uc, uint64_t address, uint32_t size, void *user)
{
    fje_counter *c = (fje_counter *)user;
    uint64_t lo, hi;
    (void)uc;
    if (address == c->entry || address == c->ret) {
        if (c->nmarks < c->capacity) c->marks[c->nmarks] = c->total;
        ++c->nmarks;
    }
    if (address < c->base || address + size > c->base + 2 * c->halfwords) {
        ++c->outside;
        return;
    }
    lo = (address - c->base) / 2;
    hi = (address + size - c->base) / 2;
    c->total += c->prefix[hi] - c->prefix[lo];
}
