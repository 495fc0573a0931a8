/* Sizes of the generated model, for the fracjoint C harness. Generated; do not edit. */
#ifndef FJ_CONFIG_H
#define FJ_CONFIG_H

#define FJ_N 2               /* links = joints */
#define FJ_NX 10              /* plant state [q, q', theta, theta', i] */
#define FJ_NP 23             /* plant parameters */
#define FJ_NK 17             /* controller parameters */
#define FJ_NZ 6              /* reference solver state */
#define FJ_PRECISION_DOUBLE 1

#endif
